# Product state for the replicas: one Redis as a StatefulSet (state is short-lived and
# TTL'd, so no persistence: an emptyDir holds its working directory).  To use a managed
# Redis instead, drop this file from kustomization.yaml and point KOOPLINE_REDIS_URL in
# configmap.yaml at it (a rediss:// URL with credentials belongs in the Secret).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: koopline-redis
  labels: {app.kubernetes.io/name: koopline-redis, app.kubernetes.io/part-of: koopline}
spec:
  serviceName: koopline-redis
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: koopline-redis}
  template:
    metadata:
      labels: {app.kubernetes.io/name: koopline-redis, app.kubernetes.io/part-of: koopline}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        runAsGroup: 999
        fsGroup: 999
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: redis
          image: docker.io/library/redis:7.4
          args: ["--save", "", "--appendonly", "no", "--maxmemory", "200mb",
                 "--maxmemory-policy", "volatile-ttl"]
          ports: [{name: redis, containerPort: 6379}]
          readinessProbe:
            exec: {command: ["redis-cli", "ping"]}
            periodSeconds: 5
          livenessProbe:
            tcpSocket: {port: redis}
            periodSeconds: 10
          resources:
            requests: {cpu: 100m, memory: 128Mi}
            limits: {memory: 256Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          emptyDir: {}
---
apiVersion: v1
kind: Service
metadata:
  name: koopline-redis
  labels: {app.kubernetes.io/name: koopline-redis, app.kubernetes.io/part-of: koopline}
spec:
  selector: {app.kubernetes.io/name: koopline-redis}
  ports: [{name: redis, port: 6379, targetPort: redis}]
