apiVersion: apps/v1
kind: Deployment
metadata:
  name: capfit-api
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: capfit-api
  template:
    metadata:
      labels:
        app.kubernetes.io/name: capfit-api
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: api
          image: capfit:latest
          args: ["serve", "--host", "0.0.0.0", "--port", "8000"]
          envFrom:
            - configMapRef:
                name: capfit-config
            - secretRef:
                name: capfit-secrets
          ports:
            - name: http
              containerPort: 8000
          readinessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 30
            failureThreshold: 5
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              memory: 2Gi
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
---
apiVersion: v1
kind: Service
metadata:
  name: capfit-api
spec:
  selector:
    app.kubernetes.io/name: capfit-api
  ports:
    - name: http
      port: 80
      targetPort: http
