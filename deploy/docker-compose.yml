# FSD detection service on a zenoh router: `docker compose -f deploy/docker-compose.yml build`, then `... up`.
#
#   router   official zenohd image; user/password authentication + access control (zenoh/router.json5)
#   fsd      the detection worker, a zenoh client of the router; scale with `--scale fsd=N`
#   replay   `fsd-service publish` of simulated clouds on lidar/<sensor>/points (role "publisher")
#   monitor  `fsd-service echo`: prints detections, latency and health (role "monitor")
#
# Services are configured only through FSD_* environment variables (see docs/DEPLOY.md) and a
# zenoh client config mounted as a secret. Variables named DEPLOY_* are read by compose itself (from the
# shell or an `.env` file next to this file, see env.example): image tags, where the secrets come from,
# the published router address.
#
# !!! The default secrets are DEVELOPMENT DEFAULTS from this repository (deploy/secrets/dev/ and the
# !!! passwords inside deploy/zenoh/client-*.json5). Replace them before exposing the router.
#
# CI validates this file with `docker-compose -f deploy/docker-compose.yml config` and runs the same
# topology as processes (tests/deploy/test_deploy_topology.py).

x-fsd-build: &fsd-build
  context: ..
  dockerfile: deploy/Dockerfile
  args:
    TORCH_VERSION: ${DEPLOY_TORCH_VERSION:-2.13.0}
    TORCH_INDEX_URL: ${DEPLOY_TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}

services:
  router:
    image: ${DEPLOY_ZENOH_IMAGE:-eclipse/zenoh:1.10.2}
    init: true
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/router.json5"]
    environment:
      RUST_LOG: ${DEPLOY_ROUTER_LOG:-info}
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
    secrets:
      - source: zenoh_users
        target: zenoh_users
    ports:
      # Loopback only by default; set DEPLOY_ROUTER_BIND=0.0.0.0 (after changing the credentials, ideally
      # with TLS, see docker-compose.tls.yml) to let LiDAR hosts on the network publish.
      - "${DEPLOY_ROUTER_BIND:-127.0.0.1}:${DEPLOY_ROUTER_PORT:-7447}:7447"
    healthcheck:
      # The image is alpine + zenohd; busybox nc checks that the zenoh port accepts connections.
      test: ["CMD-SHELL", "nc -z 127.0.0.1 7447 || exit 1"]
      interval: 30s
      timeout: 5s
      retries: 3
      start_period: 5s

  fsd:
    # No container_name and no published ports: `--scale fsd=N` starts N identical workers, each with its
    # own worker id (the default id is <hostname>-<pid>, and every replica has its own hostname).
    # The one image of the deployment is built here; replay and monitor run the same tag (pull_policy:
    # never), so `docker compose build` builds it once.
    build: *fsd-build
    image: ${DEPLOY_FSD_IMAGE:-fsd-service:latest}
    pull_policy: build
    init: true
    restart: unless-stopped
    command: ["run"]
    depends_on:
      - router
    environment:
      FSD_ZENOH_CONFIG: /run/secrets/zenoh-client.json5
      FSD_MODE: client
      FSD_CONNECT: tcp/router:7447
      # `fsd-service health` (the HEALTHCHECK) uses the tool settings: same file, same router.
      FSD_CLIENT_MODE: client
      FSD_CLIENT_CONNECT: tcp/router:7447
      FSD_LEASE_MS: "2000"
      FSD_CHECKPOINT: ${FSD_CHECKPOINT:-cpu}
      FSD_DEVICE: ${FSD_DEVICE:-cpu}
      FSD_INPUT_KEY: lidar/*/points
      FSD_MAX_BATCH: ${FSD_MAX_BATCH:-4}
      FSD_MAX_WAIT_MS: ${FSD_MAX_WAIT_MS:-5}
      FSD_INBOX_DEPTH: "1"
      # Keep below the router's rx.max_message_size (16 MiB), which drops larger messages first.
      FSD_MAX_BYTES: "16777216"
      FSD_MAX_POINTS: "1000000"
      FSD_HEALTH_PERIOD_S: "1.0"
      FSD_DRAIN_TIMEOUT_S: "10"
      OMP_NUM_THREADS: ${DEPLOY_FSD_THREADS:-4}
    secrets:
      - source: zenoh_worker_config
        target: zenoh-client.json5
    # SIGTERM drains in-flight work (FSD_DRAIN_TIMEOUT_S) before compose sends SIGKILL.
    stop_grace_period: 20s
    healthcheck:
      # --this-host: only this replica's own worker (default id <hostname>-<pid>), so that with
      # `--scale fsd=N` a hung replica fails its check instead of passing on another replica's answer.
      test: ["CMD", "fsd-service", "health", "--this-host"]
      interval: 15s
      timeout: 10s
      retries: 3
      # Model load + warm-up before the worker reports ready.
      start_period: 120s

  replay:
    image: ${DEPLOY_FSD_IMAGE:-fsd-service:latest}  # built by the fsd service
    pull_policy: never
    init: true
    restart: unless-stopped
    command: ["publish", "--source", "sim", "--sensor", "${DEPLOY_REPLAY_SENSOR:-front}", "--rate", "${DEPLOY_REPLAY_RATE_HZ:-2}"]
    depends_on:
      - router
    environment:
      FSD_ZENOH_CONFIG: /run/secrets/zenoh-client.json5
      FSD_CLIENT_MODE: client
      FSD_CLIENT_CONNECT: tcp/router:7447
    secrets:
      - source: zenoh_publisher_config
        target: zenoh-client.json5
    healthcheck:
      disable: true

  monitor:
    image: ${DEPLOY_FSD_IMAGE:-fsd-service:latest}  # built by the fsd service
    pull_policy: never
    init: true
    restart: unless-stopped
    command: ["echo"]
    depends_on:
      - router
    environment:
      FSD_ZENOH_CONFIG: /run/secrets/zenoh-client.json5
      FSD_CLIENT_MODE: client
      FSD_CLIENT_CONNECT: tcp/router:7447
      PYTHONUNBUFFERED: "1"
    secrets:
      - source: zenoh_monitor_config
        target: zenoh-client.json5
    healthcheck:
      disable: true

secrets:
  # DEVELOPMENT DEFAULTS unless overridden (see env.example).
  zenoh_users:
    file: ${DEPLOY_ZENOH_USERS_FILE:-./secrets/dev/zenoh_users.txt}
  zenoh_worker_config:
    file: ${DEPLOY_WORKER_ZENOH_CONFIG:-./zenoh/client-worker.json5}
  zenoh_publisher_config:
    file: ${DEPLOY_PUBLISHER_ZENOH_CONFIG:-./zenoh/client-publisher.json5}
  zenoh_monitor_config:
    file: ${DEPLOY_MONITOR_ZENOH_CONFIG:-./zenoh/client-monitor.json5}
