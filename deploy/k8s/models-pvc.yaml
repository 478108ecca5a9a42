# The bundle registry (a directory of published bundles and the `active` alias).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: koopline-models
spec:
  accessModes: [ReadOnlyMany]
  resources:
    requests: {storage: 1Gi}
