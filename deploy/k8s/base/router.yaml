# The zenoh router: one Deployment and the Service "router", so every FuseMap service's
# FUSEMAP_ZENOH_CONNECT is tcp/router:7447, as in docker-compose.yml. Keep the image's version
# the eclipse-zenoh version of requirements.txt. Its configuration, deploy/zenoh/router.json5
# (user/password authentication, access control), is the ConfigMap fusemap-zenoh-router, which
# deploy/zenoh/kustomization.yaml generates from that file (kustomize names it
# fusemap-zenoh-router-<hash of its content> and puts that name in the volume below, so a new
# router.json5 rolls the router); the users' passwords are the Secret fusemap-zenoh, which you
# create (docs/security.md): `kubectl -n fusemap create secret generic fusemap-zenoh
# --from-file=DIR` with DIR from `python -m fusemap.runtime.access credentials DIR`.
# One replica: two routers would each hold part of the sessions and, without router-to-router
# links in router.json5, not pass messages between them. So no PodDisruptionBudget either
# (docs/deploy.md, "Disruptions"): a drain moves it, and the services reconnect.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: router
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: router}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: router}
  template:
    metadata:
      labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: router}
    spec:
      # the image runs as root by default; zenohd needs no root (its ports are above 1024, it
      # writes nothing): nobody, as the FuseMap images (the Pod Security Standard "restricted")
      securityContext:
        runAsNonRoot: true
        runAsUser: 65534
        runAsGroup: 65534
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: router
          image: "eclipse/zenoh:1.10.2"
          # the REST plugin listens on the container's own loopback, for the probe only
          args: ["--config", "/etc/zenoh/router.json5", "--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting",
                 "--rest-http-port", "127.0.0.1:8000"]
          env:
            # zenohd's own default (z=info) plus each refused login and the connection it came on
            - {name: RUST_LOG, value: "z=info,zenoh_transport::unicast::establishment::accept=debug,zenoh_link_tcp::unicast=debug"}
          ports:
            - {name: zenoh, containerPort: 7447, protocol: TCP}
          # access control (the generated ConfigMap) and the users' dictionary (the Secret fusemap-zenoh)
          volumeMounts:
            - {name: router-config, mountPath: /etc/zenoh/router.json5, subPath: router.json5, readOnly: true}
            - {name: zenoh-users, mountPath: /run/secrets/zenoh-users, subPath: zenoh-users, readOnly: true}
          securityContext:
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
          readinessProbe:
            # the router's admin space through the REST plugin, as the compose health check
            exec:
              command: ["wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
            initialDelaySeconds: 2
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 12
          livenessProbe:
            tcpSocket: {port: zenoh}
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests: {cpu: 250m, memory: 128Mi}
            limits: {memory: 512Mi}
      volumes:
        - name: router-config
          # kustomize replaces the name with the generated one (fusemap-zenoh-router-<hash>)
          configMap: {name: fusemap-zenoh-router}
        - name: zenoh-users
          secret:
            secretName: fusemap-zenoh
            items: [{key: users.txt, path: zenoh-users}]
---
apiVersion: v1
kind: Service
metadata:
  name: router
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: router}
spec:
  selector: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: router}
  ports:
    - {name: zenoh, port: 7447, targetPort: zenoh, protocol: TCP}
