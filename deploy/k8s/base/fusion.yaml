# The fusion service: 2 replicas, jobs partitioned over them (the coordinator hands each job to
# one instance, which alone subscribes to its frames: docs/deploy.md, "Partitioning jobs by job
# id"). Each pod's instance id is its pod name (FUSEMAP_INSTANCE). Fusion keeps nothing that must
# survive it: a job whose instance is lost for FUSEMAP_JOBS_OWNER_LOST seconds is handed to
# another, and the frames it had not fused are sent again. Scale with `kubectl scale
# deployment/fusion --replicas=N`: a new instance takes new jobs only.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: fusion
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: fusion}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: fusion}
  # a new pod is up before an old one goes: the new takes new jobs, the old one's running jobs are
  # handed over when it is gone
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  template:
    metadata:
      labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: fusion}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 65534, runAsGroup: 65534, seccompProfile: {type: RuntimeDefault}}
      containers:
        - name: fusion
          image: "fusemap-fusion:latest"
          imagePullPolicy: IfNotPresent
          command: ["python", "-m", "services.fusion.main"]
          env:
            - {name: FUSEMAP_ZENOH_CONNECT, value: "tcp/router:7447"}
            - {name: FUSEMAP_ZENOH_USER, value: "fusion"}
            - {name: FUSEMAP_ZENOH_PASSWORD_FILE, value: "/run/secrets/zenoh-password"}
            - {name: FUSEMAP_FUSION_THREADS, value: "4"}
            - {name: FUSEMAP_BRANCH_DEADLINE, value: "30"}
            - {name: FUSEMAP_WORKER_TIMEOUT, value: "10"}
            - {name: FUSEMAP_LOG_LEVEL, value: "WARNING"}
            # the pod's name: the instance id on the bus, the job owner the coordinator records
            - name: FUSEMAP_INSTANCE
              valueFrom:
                fieldRef: {fieldPath: metadata.name}
          volumeMounts:
            - {name: zenoh-password, mountPath: /run/secrets/zenoh-password, subPath: zenoh-password, readOnly: true}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          resources:
            requests: {cpu: "1", memory: 384Mi}
            limits: {memory: 2Gi}
          # the compose health check: this pod's instance holds its liveliness token on the bus
          startupProbe:
            exec: {command: ["python", "-m", "fusemap.runtime.health", "fusion"]}
            periodSeconds: 5
            timeoutSeconds: 10
            failureThreshold: 36
          livenessProbe:
            exec: {command: ["python", "-m", "fusemap.runtime.health", "fusion"]}
            periodSeconds: 15
            timeoutSeconds: 10
            failureThreshold: 4
      volumes:
        # its bus password: the key fusion.password of the Secret fusemap-zenoh (docs/security.md)
        - name: zenoh-password
          secret:
            secretName: fusemap-zenoh
            items: [{key: fusion.password, path: zenoh-password}]
---
# A drain evicts one fusion instance at a time (docs/deploy.md, "Disruptions"): the other keeps
# its jobs, the evicted one's are handed over after FUSEMAP_JOBS_OWNER_LOST and their frames sent
# again. maxUnavailable, not minAvailable: it holds however many replicas there are.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: fusion
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: fusion}
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: fusion}
  # a pod that is not ready (crash-looping, waiting for the router) never holds up a drain
  unhealthyPodEvictionPolicy: AlwaysAllow
