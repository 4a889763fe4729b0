# The stack with its 2D detector workers on NVIDIA GPU nodes, in place of the CPU ones:
#   kubectl -n fusemap apply -k deploy/k8s/overlays/gpu          (docs/deploy.md, "GPU workers")
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
  - detector2d-gpu.yaml
