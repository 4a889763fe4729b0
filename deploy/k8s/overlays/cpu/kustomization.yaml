# The stack with CPU 2D detector workers: kubectl -n fusemap apply -k deploy/k8s/overlays/cpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
  - detector2d.yaml
