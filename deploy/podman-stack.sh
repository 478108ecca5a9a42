#!/usr/bin/env bash
# The stack of compose.yaml as one podman pod (no compose tool needed): two replicas of
# `koopline serve` sharing product state through Redis, Prometheus scraping both.
#
#   deploy/podman-stack.sh up      # build nothing: the images must exist (see deploy/README.md)
#   deploy/podman-stack.sh down
#
# In a pod the containers share one network namespace, so the replicas listen on different
# ports: replica a HTTP 8000 / gRPC 50051, replica b 8001 / 50052, Redis 6379, Prometheus
# 9090 (deploy/prometheus/prometheus-pod.yml scrapes 127.0.0.1:8000 and :8001).
# Environment (defaults in brackets):
#   KOOPLINE_API_TOKENS, KOOPLINE_ADMIN_TOKEN   required (≥ 16 characters each)
#   STACK_POD [koopline]                        pod name; containers are <pod>-a, -b, -redis, -prometheus
#   STACK_IMAGE [localhost/koopline:0.1.0]      the serving image (deploy/Dockerfile)
#   STACK_REDIS_IMAGE [docker.io/library/redis:7.4]
#   STACK_PROMETHEUS_IMAGE [docker.io/prom/prometheus:v2.53.0]
#   STACK_BIND [127.0.0.1]                      host address the ports are published on
#   STACK_HTTP_A/B [8000/8001] STACK_GRPC_A/B [50051/50052] STACK_PROMETHEUS [9090]
#                                               host ports (the container ports are fixed)
#   STACK_PODMAN [podman]                       the podman command (e.g. "podman --runtime runc")
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
POD=${STACK_POD:-koopline}
IMAGE=${STACK_IMAGE:-localhost/koopline:0.1.0}
REDIS_IMAGE=${STACK_REDIS_IMAGE:-docker.io/library/redis:7.4}
PROM_IMAGE=${STACK_PROMETHEUS_IMAGE:-docker.io/prom/prometheus:v2.53.0}
BIND=${STACK_BIND:-127.0.0.1}
read -r -a PODMAN <<<"${STACK_PODMAN:-podman}"

case "${1:-}" in
  down)
    "${PODMAN[@]}" pod rm -f -t 5 "$POD" >/dev/null 2>&1 || true
    "${PODMAN[@]}" volume rm -f "$POD-solvers" >/dev/null 2>&1 || true
    exit 0 ;;
  up) ;;
  *) echo "usage: $0 up|down" >&2; exit 2 ;;
esac
: "${KOOPLINE_API_TOKENS:?set KOOPLINE_API_TOKENS}" "${KOOPLINE_ADMIN_TOKEN:?set KOOPLINE_ADMIN_TOKEN}"

"${PODMAN[@]}" pod create --name "$POD" \
  -p "$BIND:${STACK_HTTP_A:-8000}:8000" -p "$BIND:${STACK_GRPC_A:-50051}:50051" \
  -p "$BIND:${STACK_HTTP_B:-8001}:8001" -p "$BIND:${STACK_GRPC_B:-50052}:50052" \
  -p "$BIND:${STACK_PROMETHEUS:-9090}:9090" >/dev/null
"${PODMAN[@]}" volume create "$POD-solvers" >/dev/null

"${PODMAN[@]}" run -d --pod "$POD" --name "$POD-redis" "$REDIS_IMAGE" \
  redis-server --save "" --appendonly no --bind 127.0.0.1 >/dev/null

# the replicas: read-only root, /tmp a tmpfs, one solver-cache volume for both (builds are
# atomic renames: concurrent replicas never load a half-written library)
replica() {  # name http grpc
  "${PODMAN[@]}" run -d --pod "$POD" --name "$POD-$1" --read-only \
    -v "$POD-solvers:/var/cache/koopline" \
    -e KOOPLINE_API_TOKENS -e KOOPLINE_ADMIN_TOKEN \
    -e KOOPLINE_HTTP_PORT="$2" -e KOOPLINE_GRPC_PORT="$3" \
    -e KOOPLINE_STATE_BACKEND=redis -e KOOPLINE_REDIS_URL=redis://127.0.0.1:6379/0 \
    -e KOOPLINE_ACCESS_LOG=false \
    "$IMAGE" >/dev/null
}
replica a 8000 50051
replica b 8001 50052

"${PODMAN[@]}" run -d --pod "$POD" --name "$POD-prometheus" \
  -v "$HERE/prometheus/prometheus-pod.yml:/etc/prometheus/prometheus.yml:ro" \
  "$PROM_IMAGE" --config.file=/etc/prometheus/prometheus.yml \
  --storage.tsdb.path=/prometheus --web.listen-address=:9090 >/dev/null
echo "pod $POD up: replica a http://$BIND:${STACK_HTTP_A:-8000}, replica b http://$BIND:${STACK_HTTP_B:-8001}, prometheus http://$BIND:${STACK_PROMETHEUS:-9090}"
