# Non-secret settings of the control service (every KOOPLINE_* env var of `koopline serve`).
apiVersion: v1
kind: ConfigMap
metadata:
  name: koopline-config
  labels: {app.kubernetes.io/name: koopline}
data:
  KOOPLINE_HOST: "0.0.0.0"
  KOOPLINE_HTTP_PORT: "8000"
  KOOPLINE_GRPC_PORT: "50051"
  KOOPLINE_MODEL_STORE: /models
  KOOPLINE_STATE_BACKEND: redis
  KOOPLINE_REDIS_URL: redis://koopline-redis:6379/0
  KOOPLINE_STATE_TTL_S: "86400"
  KOOPLINE_LATENCY_BUDGET_MS: "10"
  KOOPLINE_DRAIN_S: "5"
  KOOPLINE_SOLVER_CACHE: /var/cache/koopline
  KOOPLINE_LOG_LEVEL: INFO
