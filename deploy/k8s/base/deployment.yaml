# One vla-server replica on one GPU. Sessions live in a replica's memory: with more than one
# replica, put a session-affinity proxy in front (deploy/nginx) rather than a plain Service.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vla-server
spec:
  replicas: 1
  strategy:
    type: Recreate  # one GPU per replica: the old pod frees it before the new one starts
  selector:
    matchLabels:
      app: vla-server
  template:
    metadata:
      labels:
        app: vla-server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 30  # SIGTERM: health NOT_SERVING, queued Steps finish
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001   # the image's user "vla"
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: vla-server
          image: vla-server:latest
          imagePullPolicy: IfNotPresent
          # Appended to the image's ENTRYPOINT (--listen=0.0.0.0:50051 --metrics_listen=0.0.0.0:9464
          # --model=<tiny model>); the last of a repeated flag wins.
          args:
            - --model=$(VLA_MODEL)
            - --device=$(VLA_DEVICE)
            - --max_batch=$(VLA_MAX_BATCH)
            - --max_sessions=$(VLA_MAX_SESSIONS)
            - --kv_cache_budget_bytes=$(VLA_KV_CACHE_BUDGET_BYTES)
            - --session_ttl_seconds=$(VLA_SESSION_TTL_SECONDS)
            - --default_policy=$(VLA_DEFAULT_POLICY)
          envFrom:
            - configMapRef:
                name: vla-server-config
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9464
          resources:
            requests:
              cpu: "4"
              memory: 32Gi
              nvidia.com/gpu: 1
            limits:
              memory: 48Gi
              nvidia.com/gpu: 1
          # gRPC health (grpc.health.v1, the server as a whole): SERVING once the model is loaded
          # and the port is open, NOT_SERVING while draining after SIGTERM. Kubernetes' grpc:
          # probes speak plaintext only: deploy/k8s/tls turns on TLS and replaces them with exec
          # probes running /opt/vla/bin/vla-health-probe over TLS.
          startupProbe:  # loading a 7B checkpoint: up to 10 minutes
            grpc:
              port: 50051
            periodSeconds: 10
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 4
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
