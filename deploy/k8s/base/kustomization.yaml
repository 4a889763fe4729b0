# The stack without its 2D detector workers, which each overlay adds: overlays/cpu (CPU workers)
# or overlays/gpu (workers on NVIDIA GPU nodes). Apply an overlay, not this base:
#   kubectl -n fusemap apply -k deploy/k8s/overlays/cpu        (docs/deploy.md)
# tests/unit/test_k8s_manifests.py renders the overlays as kustomize does (only the features
# used here: resources and a configMapGenerator) and checks the result.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  # the router's ConfigMap, generated from deploy/zenoh/router.json5 itself (a kustomization
  # beside the file: kustomize reads no file above a kustomization's own folder)
  - ../../zenoh
  - router.yaml
  - coordinator.yaml
  - api.yaml
  - source.yaml
  - fusion.yaml
  - mapper.yaml
  - detector3d.yaml
  - ros2bridge.yaml
  - network-policies.yaml
