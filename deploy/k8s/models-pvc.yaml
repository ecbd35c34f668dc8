# The exported models (`trainer export ... -o kitchen.onnx`), mounted read-only by every replica.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: irvs-models
  labels:
    app.kubernetes.io/part-of: irvs
spec:
  accessModes:
    - ReadOnlyMany
  resources:
    requests:
      storage: 1Gi
