# Two replicas of the control service sharing product state through Redis, Prometheus
# scraping both, Grafana with the dashboard (optional: leave it out with
# `podman-compose up koopline-a koopline-b prometheus`).  Tokens come from your environment
# or an .env file next to this one (never committed), ≥ 16 characters each:
#   KOOPLINE_API_TOKENS=...  KOOPLINE_ADMIN_TOKEN=...
#   podman-compose -f deploy/compose.yaml up -d --build      (or: docker compose ...)
# Replica a: HTTP localhost:8000, gRPC localhost:50051; replica b: 8001 / 50052;
# Prometheus localhost:9090, Grafana localhost:3000, published on 127.0.0.1 only (other
# host ports: STACK_HTTP_A/B, STACK_GRPC_A/B, STACK_PROMETHEUS, as for podman-stack.sh).
# The same stack without a compose tool: deploy/podman-stack.sh (what the tests run).
x-koopline: &koopline
  build: {context: .., dockerfile: deploy/Dockerfile}
  image: localhost/koopline:0.1.0
  read_only: true
  tmpfs: [/tmp]
  environment:
    KOOPLINE_API_TOKENS: ${KOOPLINE_API_TOKENS:?set KOOPLINE_API_TOKENS}
    KOOPLINE_ADMIN_TOKEN: ${KOOPLINE_ADMIN_TOKEN:?set KOOPLINE_ADMIN_TOKEN}
    KOOPLINE_STATE_BACKEND: redis
    KOOPLINE_REDIS_URL: redis://redis:6379/0
    KOOPLINE_LATENCY_BUDGET_MS: "10"
  volumes:
    # the image's compiled solvers seed a new volume; mount your registry on /models (ro)
    - solver-cache:/var/cache/koopline
  depends_on: [redis]
  restart: unless-stopped
  stop_grace_period: 20s

services:
  redis:
    image: ${REDIS_IMAGE:-docker.io/library/redis:7.4}
    command: ["redis-server", "--save", "", "--appendonly", "no", "--protected-mode", "no"]
    restart: unless-stopped
  koopline-a:
    <<: *koopline
    ports: ["127.0.0.1:${STACK_HTTP_A:-8000}:8000", "127.0.0.1:${STACK_GRPC_A:-50051}:50051"]
  koopline-b:
    <<: *koopline
    ports: ["127.0.0.1:${STACK_HTTP_B:-8001}:8000", "127.0.0.1:${STACK_GRPC_B:-50052}:50051"]
  prometheus:
    image: ${PROMETHEUS_IMAGE:-docker.io/prom/prometheus:v2.53.0}
    volumes: ["./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro"]
    ports: ["127.0.0.1:${STACK_PROMETHEUS:-9090}:9090"]
    depends_on: [koopline-a, koopline-b]
  grafana:
    image: docker.io/grafana/grafana:11.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/koopline-dashboard.json:/var/lib/grafana/dashboards/koopline.json:ro
    ports: ["127.0.0.1:3000:3000"]
    depends_on: [prometheus]

volumes:
  solver-cache:
