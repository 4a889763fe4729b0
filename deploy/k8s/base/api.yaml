# The API: one replica with no state of its own (the coordinator keeps the jobs), served by the
# Service api on port 8000.
# It has no token unless FUSEMAP_API_TOKEN is set: keep the Service inside the cluster
# (ClusterIP) or put FUSEMAP_API_TOKEN in the env (from a Secret) before exposing it.
# Prometheus scrapes /metrics here: every service's metrics, the dispatch queue included.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: api
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: api}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: api}
  strategy: {type: Recreate}
  template:
    metadata:
      labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: api}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: "/metrics"
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 65534, runAsGroup: 65534, fsGroup: 65534, seccompProfile: {type: RuntimeDefault}}
      containers:
        - name: api
          image: "fusemap-api:latest"
          imagePullPolicy: IfNotPresent
          command: ["python", "-m", "services.api.main"]
          env:
            - {name: FUSEMAP_ZENOH_CONNECT, value: "tcp/router:7447"}
            - {name: FUSEMAP_ZENOH_USER, value: "api"}
            - {name: FUSEMAP_ZENOH_PASSWORD_FILE, value: "/run/secrets/zenoh-password"}
            - {name: FUSEMAP_API_PORT, value: "8000"}
            # the names it answers to, as in docker-compose.yml: the Service's (api, in its
            # namespace) and localhost (kubectl port-forward). Add the Service's full name
            # (api.NAMESPACE.svc) for clients in other namespaces, an Ingress's host before one
            - {name: FUSEMAP_API_TRUSTED_HOSTS, value: "localhost,api"}
            - {name: FUSEMAP_LOG_LEVEL, value: "WARNING"}
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
          volumeMounts:
            - {name: zenoh-password, mountPath: /run/secrets/zenoh-password, subPath: zenoh-password, readOnly: true}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          # the compose health check: GET /jobs answers. The probes (and Prometheus) name the pod
          # by its IP address, which passes the trusted-host check (a DNS rebinding needs a name);
          # the Host header says localhost all the same, one of the names the API answers to
          readinessProbe:
            httpGet: {path: /jobs, port: http, httpHeaders: [{name: Host, value: localhost}]}
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          livenessProbe:
            httpGet: {path: /jobs, port: http, httpHeaders: [{name: Host, value: localhost}]}
            initialDelaySeconds: 20
            periodSeconds: 15
            timeoutSeconds: 10
            failureThreshold: 4
          resources:
            requests: {cpu: 500m, memory: 384Mi}
            limits: {memory: 2Gi}
      volumes:
        # its bus password: the key api.password of the Secret fusemap-zenoh (docs/security.md)
        - name: zenoh-password
          secret:
            secretName: fusemap-zenoh
            items: [{key: api.password, path: zenoh-password}]
---
apiVersion: v1
kind: Service
metadata:
  name: api
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: api}
spec:
  type: ClusterIP
  selector: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: api}
  ports:
    - {name: http, port: 8000, targetPort: http, protocol: TCP}
