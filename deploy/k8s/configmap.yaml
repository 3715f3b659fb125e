apiVersion: v1
kind: ConfigMap
metadata:
  name: capfit-config
data:
  CAPFIT_ASSET_ROOTS: /data/assets
  CAPFIT_OUTPUT_ROOT: /data/out
  CAPFIT_UPLOAD_DIR: /data/out/.uploads
  CAPFIT_PROFILE_DIRS: /data/profiles
  CAPFIT_QUEUE: capfit
  CAPFIT_JOB_SOFT_LIMIT: "600"
  CAPFIT_JOB_HARD_LIMIT: "660"
  CAPFIT_VISIBILITY_TIMEOUT: "3600"
  CAPFIT_MAX_TASKS_PER_CHILD: "25"
  CAPFIT_MAX_UPLOAD_BYTES: "536870912"
  # host:port of Redis for the KEDA scaler (it reads the queue length from this address)
  REDIS_ADDRESS: redis:6379
