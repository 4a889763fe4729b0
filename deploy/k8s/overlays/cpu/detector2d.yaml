# The 2D detector workers on the CPU (docker-compose.yml's detector2d), in the CPU overlay; the
# GPU overlay has overlays/gpu/detector2d-gpu.yaml in their place. Replicas are the
# HorizontalPodAutoscaler's below.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: detector2d
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: detector2d}
spec:
  # no replicas: the HorizontalPodAutoscaler below owns them (a replicas: here would reset them
  # at every apply); a new Deployment starts with 1 and the autoscaler raises it to minReplicas
  selector:
    matchLabels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: detector2d}
  template:
    metadata:
      labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: detector2d}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 65534, runAsGroup: 65534, seccompProfile: {type: RuntimeDefault}}
      terminationGracePeriodSeconds: 30
      containers:
        - name: detector2d
          image: "fusemap-detector2d:latest"
          imagePullPolicy: IfNotPresent
          command: ["python", "-m", "services.detector2d.main"]
          env:
            - {name: FUSEMAP_ZENOH_CONNECT, value: "tcp/router:7447"}
            - {name: FUSEMAP_ZENOH_USER, value: "detector2d"}
            - {name: FUSEMAP_ZENOH_PASSWORD_FILE, value: "/run/secrets/zenoh-password"}
            - {name: FUSEMAP_DETECTOR2D_MODEL, value: "instance2d"}
            - {name: FUSEMAP_THREADS, value: "1"}
            - {name: FUSEMAP_LOG_LEVEL, value: "WARNING"}
          # your own Mask R-CNN export (docs/maskrcnn.md): mount a volume holding it on /models
          # (compose mounts ./models there) and set FUSEMAP_DETECTOR2D_MODEL / _MODEL_PATH
          volumeMounts:
            - {name: zenoh-password, mountPath: /run/secrets/zenoh-password, subPath: zenoh-password, readOnly: true}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          resources:
            requests: {cpu: "1", memory: 256Mi}
            limits: {memory: 1Gi}
          # the compose health check: this pod's instance holds its liveliness token on the bus
          startupProbe:
            exec: {command: ["python", "-m", "fusemap.runtime.health", "detector2d"]}
            periodSeconds: 5
            timeoutSeconds: 10
            failureThreshold: 36
          livenessProbe:
            exec: {command: ["python", "-m", "fusemap.runtime.health", "detector2d"]}
            periodSeconds: 15
            timeoutSeconds: 10
            failureThreshold: 4
      volumes:
        # its bus password: the key detector2d.password of the Secret fusemap-zenoh (docs/security.md)
        - name: zenoh-password
          secret:
            secretName: fusemap-zenoh
            items: [{key: detector2d.password, path: zenoh-password}]
---
# Workers of detector2d follow the fusion service's dispatch queue (docs/deploy.md, "Autoscaling"):
# fusemap_dispatch_pending{kind="detector2d"} is the requests waiting for a free worker (the queue
# depth) and fusemap_dispatch_in_flight{kind="detector2d"} the requests a worker holds. One worker per
# queued request and per held one: the queue adds workers, the held requests keep the busy ones.
# Both come from the API's /metrics through Prometheus and a metrics adapter (External metrics).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: detector2d
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: detector2d}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: detector2d}
  minReplicas: 1
  maxReplicas: 8
  metrics:
    - type: External
      external:
        metric:
          name: fusemap_dispatch_pending
          selector:
            matchLabels: {kind: detector2d}
        target: {type: AverageValue, averageValue: "1"}
    - type: External
      external:
        metric:
          name: fusemap_dispatch_in_flight
          selector:
            matchLabels: {kind: detector2d}
        target: {type: AverageValue, averageValue: "1"}
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - {type: Pods, value: 4, periodSeconds: 30}
    scaleDown:
      # the gauges are instantaneous: scale down only after five minutes of less work
      stabilizationWindowSeconds: 300
      policies:
        - {type: Pods, value: 1, periodSeconds: 60}
---
# A drain evicts one detector2d worker at a time (docs/deploy.md, "Disruptions"); the frames an
# evicted worker held go to another (its token goes away). maxUnavailable, not minAvailable: at
# the autoscaler's minimum of 1 the drain still goes on, and the frames wait for the new pod.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: detector2d
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: detector2d}
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: detector2d}
  # a pod that is not ready (crash-looping, waiting for the router) never holds up a drain
  unhealthyPodEvictionPolicy: AlwaysAllow
