# Replace the values before applying (or create the secret with kubectl / an operator):
#   kubectl -n capfit create secret generic capfit-secrets \
#     --from-literal=CAPFIT_API_TOKEN=$(openssl rand -hex 24) \
#     --from-literal=CAPFIT_BROKER_URL=redis://:PASSWORD@redis:6379/0 ...
apiVersion: v1
kind: Secret
metadata:
  name: capfit-secrets
type: Opaque
stringData:
  CAPFIT_BROKER_URL: redis://:change-me@redis:6379/0
  CAPFIT_RESULT_BACKEND: redis://:change-me@redis:6379/0
  CAPFIT_API_TOKEN: change-me-to-a-long-random-token
  REDIS_PASSWORD: change-me
