#!/usr/bin/env bash
# Smoke test of the container deployment: build the image, bring up the compose stack (router, fsd worker,
# simulated replay publisher, echo monitor), check that the worker reports healthy and that detections reach
# the monitor, then tear everything down. Uses docker or podman, whichever can run containers here.
#
#   bash deploy/smoke.sh            # exits 0, or names the step that failed and shows the logs
#
# Settings (environment): SMOKE_TIMEOUT_S (default 600: seconds each waiting step may take; the first build
# downloads torch), SMOKE_PROJECT (compose project name, default fsdsmoke), SMOKE_KEEP=1 (leave the stack up).
set -u
cd "$(dirname "$0")/.."

TIMEOUT_S=${SMOKE_TIMEOUT_S:-600}
PROJECT=${SMOKE_PROJECT:-fsdsmoke}
STEP=start

fail() {
  echo "smoke: FAILED at step '$STEP': $*" >&2
  exit 1
}

step() {
  STEP=$1
  echo "smoke: step '$STEP'"
}

step engine
ENGINE=
if command -v docker >/dev/null 2>&1 && docker info >/dev/null 2>&1; then
  ENGINE=docker
elif command -v podman >/dev/null 2>&1 && podman info >/dev/null 2>&1; then
  ENGINE=podman
  # podman keeps the image's HEALTHCHECK only in the docker image format
  export BUILDAH_FORMAT=docker
fi
[ -n "$ENGINE" ] || fail "neither docker nor podman can run containers here (is the daemon / podman installed?)"

COMPOSE=
if [ "$ENGINE" = docker ]; then
  if docker compose version >/dev/null 2>&1; then
    COMPOSE="docker compose"
  elif command -v docker-compose >/dev/null 2>&1; then
    COMPOSE="docker-compose"
  fi
else
  if podman compose version >/dev/null 2>&1; then
    COMPOSE="podman compose"
  elif command -v podman-compose >/dev/null 2>&1; then
    COMPOSE="podman-compose"
  fi
fi
[ -n "$COMPOSE" ] || fail "$ENGINE has no compose (install the compose plugin, docker-compose or podman-compose)"
echo "smoke: using $ENGINE with '$COMPOSE'"
DC="$COMPOSE -p $PROJECT -f deploy/docker-compose.yml"
# Options that not every compose has (podman-compose 1.0.x, e.g. Debian 12's, lacks both): use them only if listed.
supports() {  # supports SUBCOMMAND OPTION
  $DC "$1" --help 2>&1 | grep -q -- "$2"
}
LOGS="$DC logs"
supports logs --no-color && LOGS="$DC logs --no-color"
DOWN="$DC down -v"
supports down --remove-orphans && DOWN="$DOWN --remove-orphans"

teardown() {
  if [ "${SMOKE_KEEP:-0}" = 1 ]; then
    echo "smoke: leaving the stack up (SMOKE_KEEP=1); stop it with: $DOWN"
  else
    $DOWN >/dev/null 2>&1 || true
  fi
}
show_logs() {
  echo "---- last logs ----" >&2
  $LOGS --tail 40 >&2 2>&1 || true
}
on_exit() {
  local rc=$?
  if [ "$STEP" != build ]; then  # the stack exists from 'up' on
    [ $rc -eq 0 ] || show_logs
  fi
  teardown
  exit $rc
}
trap on_exit EXIT

step build
$DC build || fail "the image did not build"

step up
$DC up -d || fail "the stack did not start"

wait_for() {  # wait_for DESCRIPTION COMMAND...: retry COMMAND every 3 s until it succeeds or TIMEOUT_S passes
  local what=$1
  shift
  local deadline=$((SECONDS + TIMEOUT_S))
  until "$@" >/dev/null 2>&1; do
    [ $SECONDS -lt $deadline ] || fail "$what within ${TIMEOUT_S} s"
    sleep 3
  done
}

step health
wait_for "the worker did not report ready" $DC exec -T fsd fsd-service health --this-host

monitor_has_rows() {  # a detections row of the replay's sensor in the monitor's output (echo's live table)
  $LOGS monitor 2>/dev/null | grep -Eq "(^|[|[:space:]])${DEPLOY_REPLAY_SENSOR:-front}[[:space:]]+[0-9]+[[:space:]]+[0-9]+[[:space:]]"
}

step detections
wait_for "no detections reached the monitor" monitor_has_rows
$LOGS monitor 2>/dev/null | grep -E "(^|[|[:space:]])${DEPLOY_REPLAY_SENSOR:-front}[[:space:]]+[0-9]+" | tail -3

step down
STEP=done
echo "smoke: ok ($ENGINE): the worker is healthy and detections reach the monitor"
