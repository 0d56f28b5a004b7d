# deploy/k8s/base with a real checkpoint: a PersistentVolumeClaim (pvc.yaml: fill in your storage
# class and size, copy the HF OpenVLA checkpoint folder onto the volume) mounted read-only at
# /models, and --model pointing into it. `kubectl apply -k deploy/k8s/checkpoint`.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../base
  - pvc.yaml
patches:
  - path: model-volume.yaml
  - path: model-flag.yaml
