apiVersion: apps/v1
kind: Deployment
metadata:
  name: capfit-worker
spec:
  replicas: 1  # KEDA (keda-scaledobject.yaml) scales this on the queue length
  selector:
    matchLabels:
      app.kubernetes.io/name: capfit-worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: capfit-worker
    spec:
      # SIGTERM starts Celery's warm shutdown: the running job may finish (soft limit 600 s).
      terminationGracePeriodSeconds: 660
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: worker
          image: capfit:latest
          args: ["worker", "--concurrency", "2", "--hostname", "capfit@$(POD_NAME)"]
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          envFrom:
            - configMapRef:
                name: capfit-config
            - secretRef:
                name: capfit-secrets
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 8Gi
          volumeMounts:
            - name: data
              mountPath: /data/assets
              subPath: assets
              readOnly: true
            - name: data
              mountPath: /data/out
              subPath: out
            - name: data
              mountPath: /data/profiles
              subPath: profiles
              readOnly: true
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: capfit-data
