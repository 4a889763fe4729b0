# The source service: renders synthetic scenes and reads recorded sequences under /data (the
# PersistentVolumeClaim data, compose's data volume) and streams each job's frames. More replicas
# need the claim ReadWriteMany (or read-only sequences on each); the API picks one per job.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: data
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: source}
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests: {storage: 20Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: source
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: source}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: source}
  strategy: {type: Recreate}
  template:
    metadata:
      labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: source}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 65534, runAsGroup: 65534, fsGroup: 65534, seccompProfile: {type: RuntimeDefault}}
      containers:
        - name: source
          image: "fusemap-source:latest"
          imagePullPolicy: IfNotPresent
          command: ["python", "-m", "services.source.main"]
          env:
            - {name: FUSEMAP_ZENOH_CONNECT, value: "tcp/router:7447"}
            - {name: FUSEMAP_ZENOH_USER, value: "source"}
            - {name: FUSEMAP_ZENOH_PASSWORD_FILE, value: "/run/secrets/zenoh-password"}
            - {name: FUSEMAP_DATA_ROOT, value: "/data"}
            - {name: FUSEMAP_LOG_LEVEL, value: "WARNING"}
          volumeMounts:
            - {name: zenoh-password, mountPath: /run/secrets/zenoh-password, subPath: zenoh-password, readOnly: true}
            - {name: data, mountPath: /data}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          resources:
            requests: {cpu: "1", memory: 512Mi}
            limits: {memory: 2Gi}
          # the compose health check: this pod's instance holds its liveliness token on the bus
          startupProbe:
            exec: {command: ["python", "-m", "fusemap.runtime.health", "source"]}
            periodSeconds: 5
            timeoutSeconds: 10
            failureThreshold: 36
          livenessProbe:
            exec: {command: ["python", "-m", "fusemap.runtime.health", "source"]}
            periodSeconds: 15
            timeoutSeconds: 10
            failureThreshold: 4
      volumes:
        # its bus password: the key source.password of the Secret fusemap-zenoh (docs/security.md)
        - name: zenoh-password
          secret:
            secretName: fusemap-zenoh
            items: [{key: source.password, path: zenoh-password}]
        - name: data
          persistentVolumeClaim: {claimName: data}
