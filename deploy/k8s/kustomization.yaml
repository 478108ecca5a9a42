apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources: [configmap.yaml, models-pvc.yaml, redis.yaml, deployment.yaml]
# secret.example.yaml is a template: create the real koopline-tokens secret yourself
