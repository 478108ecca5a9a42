# Two replicas of the control service sharing product state through Redis, with Prometheus
# and Grafana.  Tokens come from your environment or an .env file next to this one (never
# committed):  KOOPLINE_API_TOKENS=...  KOOPLINE_ADMIN_TOKEN=...  (≥ 16 characters each)
#   docker compose -f deploy/compose.yaml up --build
# Replica a: HTTP localhost:8000, gRPC localhost:50051; replica b: 8001 / 50052.
x-koopline: &koopline
  build: {context: .., dockerfile: deploy/Dockerfile}
  image: koopline:latest
  environment:
    KOOPLINE_API_TOKENS: ${KOOPLINE_API_TOKENS:?set KOOPLINE_API_TOKENS}
    KOOPLINE_ADMIN_TOKEN: ${KOOPLINE_ADMIN_TOKEN:?set KOOPLINE_ADMIN_TOKEN}
    KOOPLINE_STATE_BACKEND: redis
    KOOPLINE_REDIS_URL: redis://redis:6379/0
    KOOPLINE_LATENCY_BUDGET_MS: "10"
  volumes:
    - ../model_store/bundles:/models
    - solver-cache:/var/cache/koopline
  depends_on: [redis]
  restart: unless-stopped
  stop_grace_period: 20s

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--save", "", "--appendonly", "no"]
  koopline-a:
    <<: *koopline
    ports: ["8000:8000", "50051:50051"]
  koopline-b:
    <<: *koopline
    ports: ["8001:8000", "50052:50051"]
  prometheus:
    image: prom/prometheus:v2.53.0
    volumes: ["./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro"]
    ports: ["9090:9090"]
  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/koopline-dashboard.json:/var/lib/grafana/dashboards/koopline.json:ro
    ports: ["3000:3000"]

volumes:
  solver-cache:
