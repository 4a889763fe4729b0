# The router's configuration as the ConfigMap fusemap-zenoh-router, for deploy/k8s/base: kustomize
# reads router.json5 here, so the ConfigMap is always this file (no copy to keep in step) and is
# named fusemap-zenoh-router-<hash of its content>, which rolls the router when the file changes.
# It lives beside the file because kustomize loads no file from above a kustomization's folder.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
configMapGenerator:
  - name: fusemap-zenoh-router
    files: [router.json5]
    options:
      labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: router}
