# Two (to six, see policy.yaml) replicas of `koopline serve` sharing product state through
# Redis.  Bundles come from a read-only volume (publish with `koopline model publish` into
# it); compiled solvers are cached per pod in an emptyDir, seeded with the image's own
# (the shipped bundles'); another bundle compiles on its first load.
# The root file system is read-only: /tmp (HOME) and the solver cache are the only
# writable places.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: koopline
  labels: {app.kubernetes.io/name: koopline}
spec:
  replicas: 2
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  selector:
    matchLabels: {app.kubernetes.io/name: koopline}
  template:
    metadata:
      labels: {app.kubernetes.io/name: koopline}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app.kubernetes.io/name: koopline}
      initContainers:
        # the image's compiled solvers (shipped bundles) into the pod's solver cache
        - name: seed-solver-cache
          image: koopline:0.1.0
          command: ["sh", "-c", "cp -a /var/cache/koopline/. /seed/"]
          resources:
            requests: {cpu: 100m, memory: 32Mi}
            limits: {memory: 64Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: solver-cache, mountPath: /seed}
      containers:
        - name: koopline
          image: koopline:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["koopline", "serve"]
          envFrom:
            - configMapRef: {name: koopline-config}
            - secretRef: {name: koopline-tokens}
          ports:
            - {name: http, containerPort: 8000}
            - {name: grpc, containerPort: 50051}
          startupProbe:
            # the first start compiles the bundle's solver (seconds); then warm-up
            httpGet: {path: /healthz, port: http}
            periodSeconds: 1
            failureThreshold: 60
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            timeoutSeconds: 2
          readinessProbe:
            # 200 once the bundle is loaded and the solver warm; 503 while draining on SIGTERM
            httpGet: {path: /readyz, port: http}
            periodSeconds: 2
            timeoutSeconds: 2
          resources:
            requests: {cpu: "1", memory: 256Mi}
            limits: {memory: 512Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: models, mountPath: /models, readOnly: true}
            - {name: solver-cache, mountPath: /var/cache/koopline}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: models
          persistentVolumeClaim: {claimName: koopline-models, readOnly: true}
        - name: solver-cache
          emptyDir: {sizeLimit: 256Mi}
        - name: tmp
          emptyDir: {sizeLimit: 64Mi}
---
apiVersion: v1
kind: Service
metadata:
  name: koopline
  labels: {app.kubernetes.io/name: koopline}
spec:
  selector: {app.kubernetes.io/name: koopline}
  ports:
    - {name: http, port: 8000, targetPort: http}
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc}
