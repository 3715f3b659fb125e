# Scale the workers on the length of the Redis list that holds queued jobs (CAPFIT_QUEUE).
apiVersion: keda.sh/v1alpha1
kind: TriggerAuthentication
metadata:
  name: capfit-redis-auth
spec:
  secretTargetRef:
    - parameter: password
      name: capfit-secrets
      key: REDIS_PASSWORD
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: capfit-worker
spec:
  scaleTargetRef:
    name: capfit-worker
  minReplicaCount: 1
  maxReplicaCount: 20
  pollingInterval: 15
  # Long cool-down: a scale-down waits for running jobs (terminationGracePeriodSeconds).
  cooldownPeriod: 600
  triggers:
    - type: redis
      metadata:
        addressFromEnv: REDIS_ADDRESS
        listName: capfit
        listLength: "4"  # queued jobs per worker pod (2 pool processes each)
        databaseIndex: "0"
      authenticationRef:
        name: capfit-redis-auth
