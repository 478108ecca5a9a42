# Template only: create the real secret out of band, e.g.
#   kubectl create secret generic koopline-tokens \
#     --from-literal=KOOPLINE_API_TOKENS="$(openssl rand -hex 24),$(openssl rand -hex 24)" \
#     --from-literal=KOOPLINE_ADMIN_TOKEN="$(openssl rand -hex 24)"
# The service refuses placeholder values such as the ones below.
apiVersion: v1
kind: Secret
metadata:
  name: koopline-tokens
type: Opaque
stringData:
  KOOPLINE_API_TOKENS: changeme
  KOOPLINE_ADMIN_TOKEN: changeme
