# Live view overlay: `docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.view.yml up`.
#
#   view   `fsd-service view`: clouds, boxes, health and latency of the router's bus as a Foxglove WebSocket
#          (subprotocol foxglove.sdk.v1 or foxglove.websocket.v1) on ws://127.0.0.1:8765 of the host
#
# The view is a zenoh client of the router with the monitor role (it reads lidar/** and fsd/**; the router
# routes every publisher's clouds and every worker's boxes to it), so clouds and boxes show together. It
# runs the image the base file's fsd service builds (with the GPU overlay, set DEPLOY_FSD_IMAGE to that
# tag). CI runs the same service as a process (tests/deploy/test_deploy_view.py).

services:
  view:
    image: ${DEPLOY_FSD_IMAGE:-fsd-service:latest}  # built by the fsd service
    pull_policy: never
    init: true
    restart: unless-stopped
    # 0.0.0.0 inside the container; the published port below decides who reaches it.
    command: ["view", "--host", "0.0.0.0", "--port", "8765"]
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
    ports:
      # Loopback only by default; DEPLOY_VIEW_BIND=0.0.0.0 shows the bus to the network (no authentication
      # on the WebSocket: anyone who reaches the port sees the clouds).
      - "${DEPLOY_VIEW_BIND:-127.0.0.1}:${DEPLOY_VIEW_PORT:-8765}:8765"
    healthcheck:
      disable: true
