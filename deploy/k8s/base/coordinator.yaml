# The coordinator: one replica (it owns the jobs), their records on the PersistentVolumeClaim
# coordinator-state (compose's coordinator-state volume, mounted on /state). Recreate: the old
# pod lets go of the volume (ReadWriteOnce) and of the jobs before the new one starts.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: coordinator-state
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: coordinator}
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests: {storage: 1Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: coordinator
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: coordinator}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: coordinator}
  strategy: {type: Recreate}
  template:
    metadata:
      labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: coordinator}
    spec:
      # the image runs as nobody; fsGroup makes the volume writable by it
      securityContext: {runAsNonRoot: true, runAsUser: 65534, runAsGroup: 65534, fsGroup: 65534, seccompProfile: {type: RuntimeDefault}}
      containers:
        - name: coordinator
          image: "fusemap-coordinator:latest"
          imagePullPolicy: IfNotPresent
          command: ["python", "-m", "services.coordinator.main"]
          env:
            - {name: FUSEMAP_ZENOH_CONNECT, value: "tcp/router:7447"}
            - {name: FUSEMAP_ZENOH_USER, value: "coordinator"}
            - {name: FUSEMAP_ZENOH_PASSWORD_FILE, value: "/run/secrets/zenoh-password"}
            - {name: FUSEMAP_JOBS_STATE_DIR, value: "/state/coordinator"}
            - {name: FUSEMAP_LOG_LEVEL, value: "WARNING"}
          volumeMounts:
            - {name: zenoh-password, mountPath: /run/secrets/zenoh-password, subPath: zenoh-password, readOnly: true}
            - {name: coordinator-state, mountPath: /state}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          resources:
            requests: {cpu: 250m, memory: 192Mi}
            limits: {memory: 2Gi}
          # the compose health check: this pod's instance holds its liveliness token on the bus
          startupProbe:
            exec: {command: ["python", "-m", "fusemap.runtime.health", "coordinator"]}
            periodSeconds: 5
            timeoutSeconds: 10
            failureThreshold: 36
          livenessProbe:
            exec: {command: ["python", "-m", "fusemap.runtime.health", "coordinator"]}
            periodSeconds: 15
            timeoutSeconds: 10
            failureThreshold: 4
      volumes:
        # its bus password: the key coordinator.password of the Secret fusemap-zenoh (docs/security.md)
        - name: zenoh-password
          secret:
            secretName: fusemap-zenoh
            items: [{key: coordinator.password, path: zenoh-password}]
        - name: coordinator-state
          persistentVolumeClaim: {claimName: coordinator-state}
