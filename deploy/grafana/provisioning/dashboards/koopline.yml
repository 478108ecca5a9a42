apiVersion: 1
providers:
  - name: koopline
    type: file
    options: {path: /var/lib/grafana/dashboards}
