# A single Redis with AOF on a persistent volume (or point CAPFIT_BROKER_URL at a managed one).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: redis
spec:
  serviceName: redis
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: capfit-redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: capfit-redis
    spec:
      containers:
        - name: redis
          image: redis:7
          args: ["--appendonly", "yes", "--appendfsync", "everysec", "--save", "",
                 "--requirepass", "$(REDIS_PASSWORD)"]
          env:
            - name: REDIS_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: capfit-secrets
                  key: REDIS_PASSWORD
          ports:
            - name: redis
              containerPort: 6379
          readinessProbe:
            tcpSocket:
              port: redis
            periodSeconds: 5
          volumeMounts:
            - name: redis-data
              mountPath: /data
  volumeClaimTemplates:
    - metadata:
        name: redis-data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 5Gi
---
apiVersion: v1
kind: Service
metadata:
  name: redis
spec:
  selector:
    app.kubernetes.io/name: capfit-redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
