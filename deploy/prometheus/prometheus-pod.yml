# Scrape both replicas of deploy/podman-stack.sh (one pod: one network namespace, so the
# replicas are 127.0.0.1:8000 and 127.0.0.1:8001).
global:
  scrape_interval: 2s
  scrape_timeout: 1s
scrape_configs:
  - job_name: koopline
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:8000"]
        labels: {replica: a}
      - targets: ["127.0.0.1:8001"]
        labels: {replica: b}
