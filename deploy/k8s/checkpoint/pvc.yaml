apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: openvla-checkpoints
spec:
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 32Gi  # openvla-7b is ~15 GB in bf16
