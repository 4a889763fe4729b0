# The mapper: a StatefulSet of 2 instances, mapper-0 and mapper-1, jobs partitioned over them
# (the coordinator hands each job to one: docs/deploy.md, "Partitioning jobs by job id"). Each
# pod's instance id is its pod name (FUSEMAP_INSTANCE), stable across restarts, and each has its
# own PersistentVolumeClaim from the template below (mapper-state-mapper-0, ...; compose's
# mapper-state volume, mounted on /state), so its maps survive it and come back with it.
# The claims are ReadWriteOnce: an instance cannot read another's maps, so a job whose mapper
# is lost for FUSEMAP_JOBS_OWNER_LOST seconds is handed to the other and mapped again from its
# source (a live job's frames cannot come again: it ends degraded, naming them); a pod back
# within that time resumes its jobs from its claim. Scale with `kubectl scale statefulset/mapper
# --replicas=N`: a new instance takes new jobs only.
apiVersion: v1
kind: Service
metadata:
  name: mapper
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: mapper}
spec:
  # headless: the StatefulSet's governing Service (stable pod names; the mapper listens on no port,
  # it is reached over the bus)
  clusterIP: None
  selector: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: mapper}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: mapper
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: mapper}
spec:
  serviceName: mapper
  replicas: 2
  # the instances do not depend on one another: start and stop them together
  podManagementPolicy: Parallel
  # one pod per instance id at a time: an updated pod replaces the old one, with its claim
  updateStrategy: {type: RollingUpdate}
  selector:
    matchLabels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: mapper}
  template:
    metadata:
      labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: mapper}
    spec:
      # the image runs as nobody; fsGroup makes the volume writable by it
      securityContext: {runAsNonRoot: true, runAsUser: 65534, runAsGroup: 65534, fsGroup: 65534, seccompProfile: {type: RuntimeDefault}}
      # time to save the maps at SIGTERM before the pod is killed
      terminationGracePeriodSeconds: 30
      containers:
        - name: mapper
          image: "fusemap-mapper:latest"
          imagePullPolicy: IfNotPresent
          command: ["python", "-m", "services.mapper.main"]
          env:
            - {name: FUSEMAP_ZENOH_CONNECT, value: "tcp/router:7447"}
            - {name: FUSEMAP_ZENOH_USER, value: "mapper"}
            - {name: FUSEMAP_ZENOH_PASSWORD_FILE, value: "/run/secrets/zenoh-password"}
            # its own claim: no {instance} (compose's shared volume has one; here no other instance's
            # maps are reachable, so a job taken over is mapped again from its source)
            - {name: FUSEMAP_STATE_DIR, value: "/state/mapper"}
            - {name: FUSEMAP_LOG_LEVEL, value: "WARNING"}
            # the pod's name (mapper-0, mapper-1, ...): the instance id on the bus, the job owner the
            # coordinator records
            - name: FUSEMAP_INSTANCE
              valueFrom:
                fieldRef: {fieldPath: metadata.name}
          volumeMounts:
            - {name: zenoh-password, mountPath: /run/secrets/zenoh-password, subPath: zenoh-password, readOnly: true}
            - {name: mapper-state, mountPath: /state}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          resources:
            requests: {cpu: 500m, memory: 256Mi}
            limits: {memory: 2Gi}
          # the compose health check: this pod's instance holds its liveliness token on the bus
          startupProbe:
            exec: {command: ["python", "-m", "fusemap.runtime.health", "mapper"]}
            periodSeconds: 5
            timeoutSeconds: 10
            failureThreshold: 36
          livenessProbe:
            exec: {command: ["python", "-m", "fusemap.runtime.health", "mapper"]}
            periodSeconds: 15
            timeoutSeconds: 10
            failureThreshold: 4
      volumes:
        # its bus password: the key mapper.password of the Secret fusemap-zenoh (docs/security.md)
        - name: zenoh-password
          secret:
            secretName: fusemap-zenoh
            items: [{key: mapper.password, path: zenoh-password}]
  # a claim per instance, kept when the StatefulSet scales down or is deleted (the maps stay)
  persistentVolumeClaimRetentionPolicy: {whenDeleted: Retain, whenScaled: Retain}
  volumeClaimTemplates:
    - apiVersion: v1
      kind: PersistentVolumeClaim
      metadata:
        name: mapper-state
        labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: mapper}
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests: {storage: 5Gi}
---
# A drain evicts one mapper instance at a time (docs/deploy.md, "Disruptions"): the pod comes
# back under its name with its claim; if that takes longer than FUSEMAP_JOBS_OWNER_LOST its
# running jobs are handed over and mapped again. maxUnavailable: it holds at any replicas.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: mapper
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: mapper}
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: mapper}
  # a pod that is not ready (crash-looping, waiting for the router) never holds up a drain
  unhealthyPodEvictionPolicy: AlwaysAllow
