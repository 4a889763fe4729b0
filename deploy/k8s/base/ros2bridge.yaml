# The ROS 2 bridge (docs/ros2.md): subscribes a robot's camera topics as rmw_zenoh publishes them
# and feeds a live job. No replica by default, as in compose: scale it up where a robot is
#   kubectl -n fusemap scale deployment/ros2bridge --replicas=1
# It logs in as the bridge role; FUSEMAP_ROS2_CONNECT (unset here) names the robot's own zenoh
# router when the robot's data is not on FuseMap's. The robot's settings (docs/ros2.md; compose
# takes them from its shell) are set on the Deployment:
#   kubectl -n fusemap set env deployment/ros2bridge FUSEMAP_ROS2_CONNECT=tcp/robot.local:7447 \
#     FUSEMAP_ROS2_POSE_TYPE=odometry FUSEMAP_ROS2_POSE_TOPIC=/odom
# and, where the API has a token, FUSEMAP_API_TOKEN from its Secret (api.yaml).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: ros2bridge
  labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: ros2bridge}
spec:
  replicas: 0
  selector:
    matchLabels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: ros2bridge}
  template:
    metadata:
      labels: {app.kubernetes.io/name: fusemap, app.kubernetes.io/component: ros2bridge}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 65534, runAsGroup: 65534, seccompProfile: {type: RuntimeDefault}}
      containers:
        - name: ros2bridge
          image: "fusemap-ros2bridge:latest"
          imagePullPolicy: IfNotPresent
          command: ["python", "-m", "services.ros2bridge.main"]
          env:
            - {name: FUSEMAP_ZENOH_CONNECT, value: "tcp/router:7447"}
            - {name: FUSEMAP_ZENOH_USER, value: "bridge"}
            - {name: FUSEMAP_ZENOH_PASSWORD_FILE, value: "/run/secrets/zenoh-password"}
            - {name: FUSEMAP_ROS2_API, value: "http://api:8000"}
            - {name: FUSEMAP_LOG_LEVEL, value: "WARNING"}
          volumeMounts:
            - {name: zenoh-password, mountPath: /run/secrets/zenoh-password, subPath: zenoh-password, readOnly: true}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          resources:
            requests: {cpu: 250m, memory: 256Mi}
            limits: {memory: 1Gi}
          startupProbe:
            exec: {command: ["python", "-m", "fusemap.runtime.health", "ros2bridge"]}
            periodSeconds: 5
            timeoutSeconds: 10
            failureThreshold: 36
          livenessProbe:
            exec: {command: ["python", "-m", "fusemap.runtime.health", "ros2bridge"]}
            periodSeconds: 15
            timeoutSeconds: 10
            failureThreshold: 4
      volumes:
        # its bus password: the key bridge.password of the Secret fusemap-zenoh (docs/security.md)
        - name: zenoh-password
          secret:
            secretName: fusemap-zenoh
            items: [{key: bridge.password, path: zenoh-password}]
