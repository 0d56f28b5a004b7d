apiVersion: v1
kind: ConfigMap
metadata:
  name: vla-server-config
data:
  VLA_MODEL: /models/openvla-7b  # the checkpoint's folder on the volume
