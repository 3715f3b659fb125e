# Assets, outputs and profiles are shared by the API and every worker (ReadWriteMany: NFS,
# CephFS, EFS, Filestore...). The paths inside the pods must be the same everywhere.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: capfit-data
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 200Gi
