# vla-server on Kubernetes: `kubectl apply -k deploy/k8s/base` (the embedded tiny model), or
# `kubectl apply -k deploy/k8s/checkpoint` (a checkpoint from a PersistentVolumeClaim).
# Set the image to the one you pushed: `kustomize edit set image vla-server=REGISTRY/vla-server:TAG`.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/name: vla-server
    includeSelectors: false
resources:
  - configmap.yaml
  - deployment.yaml
  - service.yaml
