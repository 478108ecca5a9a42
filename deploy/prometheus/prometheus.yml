# Scrape both compose replicas (in Kubernetes, use the pod annotations of deploy/k8s).
global:
  scrape_interval: 5s
scrape_configs:
  - job_name: koopline
    metrics_path: /metrics
    static_configs:
      - targets: ["koopline-a:8000"]
        labels: {replica: a}
      - targets: ["koopline-b:8000"]
        labels: {replica: b}
