# The GPU variant: kubectl apply -k deploy/k8s-gpu   (the base manifests, the service on one NVIDIA GPU per replica)
# Needs the GPU image (docker build --build-arg IRVS_DEVICE=gpu -t irvs-service:0.1.0-gpu .) and nodes with the
# NVIDIA device plugin; see docs/deploy.md. tests/deploy/test_k8s.py applies these patches and validates the result.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../k8s
patches:
  - target:
      kind: Deployment
      name: irvs-service
    patch: |-
      - op: replace
        path: /spec/template/spec/containers/0/image
        value: irvs-service:0.1.0-gpu
      # cuda, not auto: a pod whose GPU is missing fails to start instead of serving on the CPU unnoticed.
      - op: add
        path: /spec/template/spec/containers/0/env/-
        value:
          name: IRVS_DEVICE
          value: cuda
      # One GPU per replica (an extended resource: the request equals the limit).
      - op: add
        path: /spec/template/spec/containers/0/resources/requests/nvidia.com~1gpu
        value: "1"
      - op: add
        path: /spec/template/spec/containers/0/resources/limits/nvidia.com~1gpu
        value: "1"
      # The CUDA runtime and cuDNN libraries take far more host memory than the CPU build.
      - op: replace
        path: /spec/template/spec/containers/0/resources/requests/memory
        value: 2Gi
      - op: replace
        path: /spec/template/spec/containers/0/resources/limits/memory
        value: 4Gi
      # Opening the CUDA (and TensorRT) providers takes longer than the CPU engine: up to 10 minutes.
      - op: replace
        path: /spec/template/spec/containers/0/startupProbe/failureThreshold
        value: 300
      # GPU nodes are commonly tainted so that only pods asking for a GPU land there.
      - op: add
        path: /spec/template/spec/tolerations
        value:
          - key: nvidia.com/gpu
            operator: Exists
            effect: NoSchedule
