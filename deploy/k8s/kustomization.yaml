# kubectl apply -k deploy/k8s   (after the model file is on the irvs-models volume; see docs/deploy.md)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: irvs
resources:
  - namespace.yaml
  - models-pvc.yaml
  - zenoh-config.yaml
  - zenoh-router.yaml
  - service.yaml
  - hpa.yaml
