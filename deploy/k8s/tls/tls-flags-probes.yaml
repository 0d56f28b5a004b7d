# Appends the TLS flags to the server's args and turns its three grpc: probes into exec probes
# (same timings as deploy/k8s/base/deployment.yaml).
- op: add
  path: /spec/template/spec/containers/0/args/-
  value: --tls_cert=/etc/vla/tls/tls.crt
- op: add
  path: /spec/template/spec/containers/0/args/-
  value: --tls_key=/etc/vla/tls/tls.key
- op: replace
  path: /spec/template/spec/containers/0/startupProbe
  value:
    exec:
      command: [/opt/vla/bin/vla-health-probe, --server=127.0.0.1:50051,
                --tls_ca=/etc/vla/tls/ca.crt, --tls_server_name=vla-server, --timeout_s=5]
    periodSeconds: 10
    timeoutSeconds: 6
    failureThreshold: 60
- op: replace
  path: /spec/template/spec/containers/0/readinessProbe
  value:
    exec:
      command: [/opt/vla/bin/vla-health-probe, --server=127.0.0.1:50051,
                --tls_ca=/etc/vla/tls/ca.crt, --tls_server_name=vla-server, --timeout_s=3]
    periodSeconds: 5
    timeoutSeconds: 4
    failureThreshold: 2
- op: replace
  path: /spec/template/spec/containers/0/livenessProbe
  value:
    exec:
      command: [/opt/vla/bin/vla-health-probe, --server=127.0.0.1:50051,
                --tls_ca=/etc/vla/tls/ca.crt, --tls_server_name=vla-server, --timeout_s=5]
    periodSeconds: 15
    timeoutSeconds: 6
    failureThreshold: 4
