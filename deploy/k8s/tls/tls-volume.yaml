apiVersion: apps/v1
kind: Deployment
metadata:
  name: vla-server
spec:
  template:
    spec:
      securityContext:
        fsGroup: 10001  # the Secret's files belong to the image's group, so 0440 lets it read
      volumes:
        - name: tls
          secret:
            secretName: vla-server-tls
            defaultMode: 0440
      containers:
        - name: vla-server
          volumeMounts:
            - name: tls
              mountPath: /etc/vla/tls
              readOnly: true
