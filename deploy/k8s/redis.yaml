# A single Redis for product state (state is short-lived, TTL'd; no persistence needed).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: koopline-redis
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: koopline-redis}
  template:
    metadata:
      labels: {app.kubernetes.io/name: koopline-redis}
    spec:
      containers:
        - name: redis
          image: redis:7-alpine
          args: ["--save", "", "--appendonly", "no"]
          ports: [{containerPort: 6379}]
          readinessProbe:
            exec: {command: ["redis-cli", "ping"]}
---
apiVersion: v1
kind: Service
metadata:
  name: koopline-redis
spec:
  selector: {app.kubernetes.io/name: koopline-redis}
  ports: [{port: 6379}]
