"""irvs service: load an exported energy-based policy (ONNX) and serve actions. Never imports torch."""

import os

# ONNX Runtime's telemetry (1.32 on Linux) is read when onnxruntime is first imported: it writes a device id
# under $HOME, may upload events, and warns in ANSI colour where $HOME is not writable (a container's non-root
# user). A server sends nothing home; ORT_DISABLE_TELEMETRY=0 in the environment turns it back on.
os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")
