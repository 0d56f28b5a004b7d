# gRPC (50051) and Prometheus metrics (9464) of the vla-server pods.
apiVersion: v1
kind: Service
metadata:
  name: vla-server
spec:
  selector:
    app: vla-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
    - name: metrics
      port: 9464
      targetPort: metrics
