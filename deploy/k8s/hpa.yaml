# Scale the replicas on CPU: one sampler call keeps the cores busy, so CPU tracks load directly.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: irvs-service
  labels:
    app.kubernetes.io/part-of: irvs
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: irvs-service
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      # A new replica pays for model load and warm-up: do not drop one on a short lull.
      stabilizationWindowSeconds: 300
