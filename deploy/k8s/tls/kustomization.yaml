# deploy/k8s/base with TLS on the gRPC port. The server's certificate comes from the Secret
# vla-server-tls, mounted read-only at /etc/vla/tls:
#   kubectl create secret generic vla-server-tls --from-file=tls.crt=server.pem \
#     --from-file=tls.key=server.key --from-file=ca.crt=ca.pem
# The certificate must name the Service (DNS vla-server) besides the names clients use: the
# probes check it under that name. Kubernetes' grpc: probes speak plaintext only, so the three
# probes become exec probes running the image's vla-health-probe over TLS (grpc.health.v1; no
# bearer token needed). `kubectl apply -k deploy/k8s/tls`.
# Mutual TLS: add `--tls_client_ca=/etc/vla/tls/ca.crt` to the server's flags and give every
# probe command `--tls_cert=` / `--tls_key=` of a client certificate kept in the same Secret.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../base
patches:
  - path: tls-volume.yaml  # strategic merge: the Secret's volume and its mount
  - path: tls-flags-probes.yaml  # JSON 6902: TLS flags appended, the probes replaced
    target:
      kind: Deployment
      name: vla-server
