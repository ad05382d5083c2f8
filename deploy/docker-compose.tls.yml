# TLS + mTLS overlay: the router listens on tls/0.0.0.0:7447 and every client presents a certificate
# from the development CA, in addition to its password. Generate the throwaway PKI first:
#
#   deploy/tls/gen-certs.sh                  # writes deploy/tls/dev/{ca,router,worker,publisher,monitor}.*
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.tls.yml up --build
#
# DEPLOY_TLS_DIR points at another directory of the same file names (your own CA) for real deployments.

services:
  router:
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh/router-tls.json5:/etc/zenoh/router.json5:ro
    secrets:
      - { source: tls_ca, target: ca.pem }
      - { source: tls_router_cert, target: router.pem }
      - { source: tls_router_key, target: router.key }

  fsd:
    environment:
      FSD_CONNECT: tls/router:7447
      FSD_CLIENT_CONNECT: tls/router:7447
    secrets:
      - { source: tls_ca, target: ca.pem }
      - { source: tls_worker_cert, target: worker.pem }
      - { source: tls_worker_key, target: worker.key }

  replay:
    environment:
      FSD_CLIENT_CONNECT: tls/router:7447
    secrets:
      - { source: tls_ca, target: ca.pem }
      - { source: tls_publisher_cert, target: publisher.pem }
      - { source: tls_publisher_key, target: publisher.key }

  monitor:
    environment:
      FSD_CLIENT_CONNECT: tls/router:7447
    secrets:
      - { source: tls_ca, target: ca.pem }
      - { source: tls_monitor_cert, target: monitor.pem }
      - { source: tls_monitor_key, target: monitor.key }

secrets:
  # Same secret names as the base file, so the client configs are replaced, not added.
  zenoh_worker_config:
    file: ${DEPLOY_WORKER_ZENOH_TLS_CONFIG:-./zenoh/client-tls-worker.json5}
  zenoh_publisher_config:
    file: ${DEPLOY_PUBLISHER_ZENOH_TLS_CONFIG:-./zenoh/client-tls-publisher.json5}
  zenoh_monitor_config:
    file: ${DEPLOY_MONITOR_ZENOH_TLS_CONFIG:-./zenoh/client-tls-monitor.json5}
  tls_ca:
    file: ${DEPLOY_TLS_DIR:-./tls/dev}/ca.pem
  tls_router_cert:
    file: ${DEPLOY_TLS_DIR:-./tls/dev}/router.pem
  tls_router_key:
    file: ${DEPLOY_TLS_DIR:-./tls/dev}/router.key
  tls_worker_cert:
    file: ${DEPLOY_TLS_DIR:-./tls/dev}/worker.pem
  tls_worker_key:
    file: ${DEPLOY_TLS_DIR:-./tls/dev}/worker.key
  tls_publisher_cert:
    file: ${DEPLOY_TLS_DIR:-./tls/dev}/publisher.pem
  tls_publisher_key:
    file: ${DEPLOY_TLS_DIR:-./tls/dev}/publisher.key
  tls_monitor_cert:
    file: ${DEPLOY_TLS_DIR:-./tls/dev}/monitor.pem
  tls_monitor_key:
    file: ${DEPLOY_TLS_DIR:-./tls/dev}/monitor.key
