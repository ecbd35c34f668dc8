"""irvs service: load an exported energy-based policy (ONNX) and serve actions. Never imports torch."""
