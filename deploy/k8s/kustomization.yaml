apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources: [configmap.yaml, models-pvc.yaml, redis.yaml, deployment.yaml, policy.yaml]
# secret.example.yaml is a template: create the real koopline-tokens secret yourself
# The image is pinned by version; point it at your registry here (or by digest: `digest:`)
images:
  - name: koopline
    newName: koopline
    newTag: 0.1.0
