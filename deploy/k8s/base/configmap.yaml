# vla-server's flags (deployment.yaml passes each as --flag=$(VAR)); edit and re-apply, then
# `kubectl rollout restart deployment/vla-server`.
apiVersion: v1
kind: ConfigMap
metadata:
  name: vla-server-config
data:
  VLA_MODEL: /opt/vla/models/openvla-tiny   # the embedded tiny model; checkpoint/: /models/...
  VLA_DEVICE: auto                          # the requested GPU when visible, else the CPU
  VLA_MAX_BATCH: "8"
  VLA_MAX_SESSIONS: "1024"
  VLA_KV_CACHE_BUDGET_BYTES: "0"            # auto: free GPU memory after the weights - reserve
  VLA_SESSION_TTL_SECONDS: "600"
  VLA_DEFAULT_POLICY: infoentropy
