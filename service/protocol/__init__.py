"""What the service and every client agree on, written once: the sampler spec and per-request settings
(`sampler`), the request/answer/error schemas (`schemas`), the sentences pydantic's errors become (`errors`),
the model-name rule and Zenoh key expressions (`keys`) and the Zenoh session configuration (`zenoh_config`).

Torch-free and light: importing any module here pulls in pydantic and numpy only (`zenoh_config` also needs
eclipse-zenoh), never FastAPI or ONNX Runtime, so clients import it as they are.
"""
