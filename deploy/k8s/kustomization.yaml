# kubectl apply -k deploy/k8s   (edit secret.yaml first; KEDA must be installed for
# keda-scaledobject.yaml)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: capfit
resources:
  - namespace.yaml
  - configmap.yaml
  - secret.yaml
  - storage.yaml
  - redis.yaml
  - api.yaml
  - worker.yaml
  - keda-scaledobject.yaml
labels:
  - pairs:
      app.kubernetes.io/part-of: capfit
