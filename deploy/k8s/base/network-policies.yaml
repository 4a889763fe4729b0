# Who may open a connection to which FuseMap pod (docs/deploy.md, "Network policies"). They take
# effect on a cluster whose network plugin enforces NetworkPolicies (Calico, Cilium, ...); elsewhere
# they are accepted and do nothing. Egress is not restricted.
#
# First, no ingress to any FuseMap pod but what the policies below allow: fusion, the mapper, the
# source, the coordinator and the detector workers listen on no port (they connect to the router),
# so nothing may connect to them. The kubelet's probes are not affected: traffic from the pod's own
# node is always allowed.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: fusemap-default-deny-ingress
  labels: {app.kubernetes.io/name: fusemap}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: fusemap}
  policyTypes: [Ingress]
---
# The router (port 7447) only from the pods of the bus's roles in this namespace: the services, the ROS 2 bridge
# and the detector workers, CPU and GPU. A robot bridge outside the cluster (the bridge role,
# docs/security.md) needs a rule of its own here, an ipBlock with its addresses, besides a
# Service that reaches it.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: router
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: router}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: router}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchExpressions:
              - {key: app.kubernetes.io/name, operator: In, values: [fusemap]}
              - key: app.kubernetes.io/component
                operator: In
                values: [api, coordinator, source, fusion, mapper, detector2d, detector2d-gpu, detector3d, ros2bridge]
      ports:
        - {protocol: TCP, port: 7447}
---
# The API (port 8000) from anywhere: its clients, an Ingress controller, Prometheus scraping its
# /metrics (every service's metrics, gathered over the bus: the only scrape target). It checks its
# clients itself: FUSEMAP_API_TOKEN and FUSEMAP_API_TRUSTED_HOSTS (api.yaml). Narrow `from` to
# your Ingress controller's and Prometheus's namespaces if nothing else should reach it.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: api
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: api}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: api}
  policyTypes: [Ingress]
  ingress:
    - ports:
        - {protocol: TCP, port: 8000}
