# FuseMap on one host: `docker compose up --build`, then the API is on http://localhost:8000.
# More detector workers: `docker compose up --scale detector2d=3 --scale detector3d=2`.
# More fusion and mapper instances (jobs are partitioned over them: each job has one of each,
# docs/deploy.md, "Partitioning jobs by job id"): `docker compose up --scale fusion=2 --scale mapper=2`.
# `fusemap up` runs the same services, with the same commands and FUSEMAP_* environment, as
# local processes (the router as a Python zenoh session in router mode).
#
# Published ports are bound to this host's loopback (127.0.0.1) only: the API has no token unless
# FUSEMAP_API_TOKEN is set. To reach them from other hosts, drop the "127.0.0.1:" prefix of a
# port ("8000:8000" listens on every interface), or bind the address of one interface instead
# ("192.0.2.10:8000:8000").
# The bus: the router (deploy/zenoh/router.json5) takes only sessions that log in with a user and
# password, and lets each user (a role: one per service, plus bridge and admin) use only its own
# keys. Each service reads its password from the secret mounted on /run/secrets/zenoh-password.
# The secrets below are the DEVELOPMENT credentials of deploy/zenoh/dev/ (in the repository, so
# known to everyone): make your own with `python -m fusemap.runtime.access credentials DIR` and
# start with `ZENOH_SECRETS_DIR=DIR docker compose up` (docs/security.md).
# Your own Mask R-CNN export (docs/maskrcnn.md): put it in ./models, which detector2d mounts
# read-only on /models, and set FUSEMAP_DETECTOR2D_MODEL / FUSEMAP_DETECTOR2D_MODEL_PATH.
name: fusemap

services:
  router:
    # the zenoh router; keep its version the eclipse-zenoh version of requirements.txt
    image: "eclipse/zenoh:1.10.2"
    # the REST plugin listens on the container's own loopback, for the health check only
    command: ["--config", "/etc/zenoh/router.json5", "--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting",
              "--rest-http-port", "127.0.0.1:8000"]
    environment:
      # zenohd's own default (z=info) plus each refused login and the connection it came on
      # (docs/security.md, "Refused logins are logged")
      RUST_LOG: "z=info,zenoh_transport::unicast::establishment::accept=debug,zenoh_link_tcp::unicast=debug"
    # access control and user/password authentication; the users' dictionary is a secret
    configs:
      - source: zenoh-router
        target: "/etc/zenoh/router.json5"
    secrets:
      - source: zenoh-users
        target: zenoh-users
    ports:
      - "127.0.0.1:7447:7447"
    healthcheck:
      # the router's admin space through the REST plugin (busybox wget: the image is alpine)
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      interval: "5s"
      timeout: "3s"
      retries: 12
      start_period: "5s"
    restart: unless-stopped

  detector2d:
    build:
      context: "."
      dockerfile: "services/detector2d/Dockerfile"
    command: ["python", "-m", "services.detector2d.main"]
    environment:
      FUSEMAP_ZENOH_CONNECT: "tcp/router:7447"
      FUSEMAP_ZENOH_USER: "detector2d"
      FUSEMAP_ZENOH_PASSWORD_FILE: "/run/secrets/zenoh-password"
      FUSEMAP_DETECTOR2D_MODEL: "instance2d"
      FUSEMAP_THREADS: "1"
      FUSEMAP_LOG_LEVEL: "WARNING"
    volumes:
      - "./models:/models:ro"
    deploy:
      replicas: 2
    secrets:
      - source: zenoh-detector2d
        target: zenoh-password
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-m", "fusemap.runtime.health", "detector2d"]
      interval: "15s"
      timeout: "10s"
      retries: 3
    restart: unless-stopped

  detector3d:
    build:
      context: "."
      dockerfile: "services/detector3d/Dockerfile"
    command: ["python", "-m", "services.detector3d.main"]
    environment:
      FUSEMAP_ZENOH_CONNECT: "tcp/router:7447"
      FUSEMAP_ZENOH_USER: "detector3d"
      FUSEMAP_ZENOH_PASSWORD_FILE: "/run/secrets/zenoh-password"
      FUSEMAP_DETECTOR3D_METHOD: "segments"
      FUSEMAP_THREADS: "1"
      FUSEMAP_LOG_LEVEL: "WARNING"
    deploy:
      replicas: 1
    secrets:
      - source: zenoh-detector3d
        target: zenoh-password
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-m", "fusemap.runtime.health", "detector3d"]
      interval: "15s"
      timeout: "10s"
      retries: 3
    restart: unless-stopped

  # stateless: each replica fuses the frames of the jobs the coordinator hands it
  fusion:
    build:
      context: "."
      dockerfile: "services/fusion/Dockerfile"
    command: ["python", "-m", "services.fusion.main"]
    environment:
      FUSEMAP_ZENOH_CONNECT: "tcp/router:7447"
      FUSEMAP_ZENOH_USER: "fusion"
      FUSEMAP_ZENOH_PASSWORD_FILE: "/run/secrets/zenoh-password"
      FUSEMAP_FUSION_THREADS: "4"
      FUSEMAP_BRANCH_DEADLINE: "30"
      FUSEMAP_WORKER_TIMEOUT: "10"
      FUSEMAP_LOG_LEVEL: "WARNING"
    secrets:
      - source: zenoh-fusion
        target: zenoh-password
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-m", "fusemap.runtime.health", "fusion"]
      interval: "15s"
      timeout: "10s"
      retries: 3
    restart: unless-stopped

  mapper:
    build:
      context: "."
      dockerfile: "services/mapper/Dockerfile"
    command: ["python", "-m", "services.mapper.main"]
    environment:
      FUSEMAP_ZENOH_CONNECT: "tcp/router:7447"
      FUSEMAP_ZENOH_USER: "mapper"
      FUSEMAP_ZENOH_PASSWORD_FILE: "/run/secrets/zenoh-password"
      # a folder per instance on the volume every replica shares ({instance}: the instance id,
      # replaced by the mapper), so a replica taking over a lost one's job starts from its map
      FUSEMAP_STATE_DIR: "/state/mapper/{instance}"
      FUSEMAP_LOG_LEVEL: "WARNING"
    volumes:
      - "mapper-state:/state"
    secrets:
      - source: zenoh-mapper
        target: zenoh-password
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-m", "fusemap.runtime.health", "mapper"]
      interval: "15s"
      timeout: "10s"
      retries: 3
    restart: unless-stopped

  # renders synthetic scenes and reads recorded sequences (open3d) and streams a job's frames
  source:
    build:
      context: "."
      dockerfile: "services/source/Dockerfile"
    command: ["python", "-m", "services.source.main"]
    environment:
      FUSEMAP_ZENOH_CONNECT: "tcp/router:7447"
      FUSEMAP_ZENOH_USER: "source"
      FUSEMAP_ZENOH_PASSWORD_FILE: "/run/secrets/zenoh-password"
      FUSEMAP_DATA_ROOT: "/data"
      FUSEMAP_LOG_LEVEL: "WARNING"
    volumes:
      - "data:/data"
    secrets:
      - source: zenoh-source
        target: zenoh-password
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-m", "fusemap.runtime.health", "source"]
      interval: "15s"
      timeout: "10s"
      retries: 3
    restart: unless-stopped

  # every job's lifecycle: the API asks it; it opens sources, follows the frames, sees each map through
  coordinator:
    build:
      context: "."
      dockerfile: "services/coordinator/Dockerfile"
    command: ["python", "-m", "services.coordinator.main"]
    environment:
      FUSEMAP_ZENOH_CONNECT: "tcp/router:7447"
      FUSEMAP_ZENOH_USER: "coordinator"
      FUSEMAP_ZENOH_PASSWORD_FILE: "/run/secrets/zenoh-password"
      FUSEMAP_JOBS_STATE_DIR: "/state/coordinator"
      FUSEMAP_LOG_LEVEL: "WARNING"
    volumes:
      - "coordinator-state:/state"
    secrets:
      - source: zenoh-coordinator
        target: zenoh-password
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-m", "fusemap.runtime.health", "coordinator"]
      interval: "15s"
      timeout: "10s"
      retries: 3
    restart: unless-stopped

  api:
    build:
      context: "."
      dockerfile: "services/api/Dockerfile"
    command: ["python", "-m", "services.api.main"]
    environment:
      FUSEMAP_ZENOH_CONNECT: "tcp/router:7447"
      FUSEMAP_ZENOH_USER: "api"
      FUSEMAP_ZENOH_PASSWORD_FILE: "/run/secrets/zenoh-password"
      FUSEMAP_API_PORT: "8000"
      # the names it answers to: localhost (the published port) and api (its name on this network,
      # and the Service's in deploy/k8s/base/api.yaml); an IP address always passes (docs/security.md)
      FUSEMAP_API_TRUSTED_HOSTS: "localhost,api"
      FUSEMAP_LOG_LEVEL: "WARNING"
    ports:
      - "127.0.0.1:8000:8000"
    secrets:
      - source: zenoh-api
        target: zenoh-password
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/jobs', timeout=5)"]
      interval: "15s"
      timeout: "10s"
      retries: 3
    restart: unless-stopped

  # a ROS 2 robot's camera topics (rmw_zenoh) fed to live jobs (docs/ros2.md); none runs unless
  # asked: `docker compose up --scale ros2bridge=1` (`fusemap up --scale ros2bridge=1`), with the
  # robot's topics and router in FUSEMAP_ROS2_* (docs/configuration.md)
  ros2bridge:
    build:
      context: "."
      dockerfile: "services/ros2bridge/Dockerfile"
    command: ["python", "-m", "services.ros2bridge.main"]
    environment:
      FUSEMAP_ZENOH_CONNECT: "tcp/router:7447"
      FUSEMAP_ZENOH_USER: "bridge"
      FUSEMAP_ZENOH_PASSWORD_FILE: "/run/secrets/zenoh-password"
      FUSEMAP_ROS2_API: "http://api:8000"
      FUSEMAP_LOG_LEVEL: "WARNING"
      # the robot and its topics: taken from the shell that runs `docker compose up` or `fusemap
      # up` when set there, the defaults of docs/configuration.md otherwise (docs/ros2.md)
      FUSEMAP_ROS2_CONNECT:
      FUSEMAP_ROS2_KEY_FORMAT:
      FUSEMAP_ROS2_DOMAIN_ID:
      FUSEMAP_ROS2_RGB_TOPIC:
      FUSEMAP_ROS2_RGB_TYPE:
      FUSEMAP_ROS2_DEPTH_TOPIC:
      FUSEMAP_ROS2_DEPTH_TYPE:
      FUSEMAP_ROS2_INFO_TOPIC:
      FUSEMAP_ROS2_POSE_TOPIC:
      FUSEMAP_ROS2_POSE_TYPE:
      FUSEMAP_ROS2_POSE_FRAME:
      FUSEMAP_ROS2_CAMERA_FRAME:
      FUSEMAP_ROS2_WORLD_FRAME:
      FUSEMAP_ROS2_MAX_DIFFERENCE:
      FUSEMAP_ROS2_IDLE_TIMEOUT:
      FUSEMAP_ROS2_JOB:
      FUSEMAP_ROS2_BRIDGE_TOKEN:
      FUSEMAP_ROS2_MODE:
      FUSEMAP_API_TOKEN:
    deploy:
      replicas: 0
    secrets:
      - source: zenoh-bridge
        target: zenoh-password
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-m", "fusemap.runtime.health", "ros2bridge"]
      interval: "15s"
      timeout: "10s"
      retries: 3
    restart: unless-stopped

volumes:
  data: {}
  mapper-state: {}
  coordinator-state: {}

configs:
  zenoh-router:
    file: "./deploy/zenoh/router.json5"

# the bus credentials: files of ZENOH_SECRETS_DIR, by default the development ones
secrets:
  zenoh-users:
    file: "${ZENOH_SECRETS_DIR:-./deploy/zenoh/dev}/users.txt"
  zenoh-detector2d:
    file: "${ZENOH_SECRETS_DIR:-./deploy/zenoh/dev}/detector2d.password"
  zenoh-detector3d:
    file: "${ZENOH_SECRETS_DIR:-./deploy/zenoh/dev}/detector3d.password"
  zenoh-fusion:
    file: "${ZENOH_SECRETS_DIR:-./deploy/zenoh/dev}/fusion.password"
  zenoh-mapper:
    file: "${ZENOH_SECRETS_DIR:-./deploy/zenoh/dev}/mapper.password"
  zenoh-source:
    file: "${ZENOH_SECRETS_DIR:-./deploy/zenoh/dev}/source.password"
  zenoh-coordinator:
    file: "${ZENOH_SECRETS_DIR:-./deploy/zenoh/dev}/coordinator.password"
  zenoh-api:
    file: "${ZENOH_SECRETS_DIR:-./deploy/zenoh/dev}/api.password"
  zenoh-bridge:
    file: "${ZENOH_SECRETS_DIR:-./deploy/zenoh/dev}/bridge.password"
