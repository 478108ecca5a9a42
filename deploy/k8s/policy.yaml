# Availability and scaling of the control service: at most one replica down at a time
# for voluntary disruptions (node drains, upgrades); 2 to 6 replicas on CPU.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: koopline
  labels: {app.kubernetes.io/name: koopline}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: koopline}
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: koopline
  labels: {app.kubernetes.io/name: koopline}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: koopline}
  minReplicas: 2
  maxReplicas: 6
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 60}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
---
# Who may talk to whom: the service takes HTTP/gRPC from anywhere (the line gateways) and
# reaches only Redis and DNS; Redis takes connections from the service only.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: koopline
  labels: {app.kubernetes.io/name: koopline}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: koopline}
  policyTypes: [Ingress, Egress]
  ingress:
    - ports:
        - {protocol: TCP, port: 8000}
        - {protocol: TCP, port: 50051}
  egress:
    - to:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: koopline-redis}
      ports: [{protocol: TCP, port: 6379}]
    - ports:
        - {protocol: UDP, port: 53}
        - {protocol: TCP, port: 53}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: koopline-redis
  labels: {app.kubernetes.io/name: koopline-redis}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: koopline-redis}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: koopline}
      ports: [{protocol: TCP, port: 6379}]
