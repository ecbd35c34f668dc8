apiVersion: v1
kind: Namespace
metadata:
  name: irvs
  labels:
    app.kubernetes.io/part-of: irvs
    # The pods below run as non-root with no privileges: enforce the restricted profile.
    pod-security.kubernetes.io/enforce: restricted
