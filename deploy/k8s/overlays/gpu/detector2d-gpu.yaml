# The 2D detector workers on NVIDIA GPU nodes: the same worker with onnxruntime's CUDA execution
# provider (FUSEMAP_DETECTOR2D_PROVIDERS), one GPU each, scheduled only on nodes labelled as
# having one. The image must carry onnxruntime-gpu instead of onnxruntime (docs/deploy.md, "GPU
# workers"); with the CPU package the worker refuses to start and says why. The GPU overlay runs
# these in place of the CPU detector2d (overlays/cpu/detector2d.yaml). An overlay listing both
# files runs both: they answer under fusemap/workers/detector2d/*, so the fusion service balances
# over all of them, and their autoscalers read the same metric (give the CPU one a low
# maxReplicas).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: detector2d-gpu
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: detector2d-gpu}
spec:
  # no replicas: the HorizontalPodAutoscaler below owns them (a replicas: here would reset them
  # at every apply); a new Deployment starts with 1 and the autoscaler raises it to minReplicas
  selector:
    matchLabels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: detector2d-gpu}
  template:
    metadata:
      labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: detector2d-gpu}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 65534, runAsGroup: 65534, seccompProfile: {type: RuntimeDefault}}
      # the label NVIDIA's GPU feature discovery (GPU operator) puts on GPU nodes
      nodeSelector:
        nvidia.com/gpu.present: "true"
      tolerations:
        - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
      containers:
        - name: detector2d
          image: "fusemap-detector2d-gpu:latest"
          imagePullPolicy: IfNotPresent
          command: ["python", "-m", "services.detector2d.main"]
          env:
            - {name: FUSEMAP_ZENOH_CONNECT, value: "tcp/router:7447"}
            - {name: FUSEMAP_ZENOH_USER, value: "detector2d"}
            - {name: FUSEMAP_ZENOH_PASSWORD_FILE, value: "/run/secrets/zenoh-password"}
            - {name: FUSEMAP_DETECTOR2D_MODEL, value: "instance2d"}
            - {name: FUSEMAP_THREADS, value: "1"}
            - {name: FUSEMAP_LOG_LEVEL, value: "WARNING"}
            # CUDA first; the CPU takes the operators CUDA has no kernel for
            - {name: FUSEMAP_DETECTOR2D_PROVIDERS, value: "CUDAExecutionProvider,CPUExecutionProvider"}
          volumeMounts:
            - {name: zenoh-password, mountPath: /run/secrets/zenoh-password, subPath: zenoh-password, readOnly: true}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {memory: 4Gi, nvidia.com/gpu: 1}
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
  name: detector2d-gpu
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: detector2d-gpu}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: detector2d-gpu}
  minReplicas: 1
  maxReplicas: 4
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
# A drain evicts one GPU detector2d worker at a time (docs/deploy.md, "Disruptions"); the frames an
# evicted worker held go to another (its token goes away). maxUnavailable, not minAvailable: at
# the autoscaler's minimum of 1 the drain still goes on, and the frames wait for the new pod.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: detector2d-gpu
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: detector2d-gpu}
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: detector2d-gpu}
  # a pod that is not ready (crash-looping, waiting for the router) never holds up a drain
  unhealthyPodEvictionPolicy: AlwaysAllow
