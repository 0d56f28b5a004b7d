apiVersion: apps/v1
kind: Deployment
metadata:
  name: vla-server
spec:
  template:
    spec:
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: openvla-checkpoints
            readOnly: true
      containers:
        - name: vla-server
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
