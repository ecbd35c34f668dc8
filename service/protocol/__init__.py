"""What the service, the clients and the trainer share, written once: the sampler spec and per-request settings
(`sampler`), the request/answer/error schemas (`schemas`), the sentences pydantic's errors become (`errors`),
the model-name rule and Zenoh key expressions (`keys`), the Zenoh session configuration (`zenoh_config`), the
model card (`card`), raw <-> normalised units (`normalization`), dict-observation flattening (`observations`)
and what the machine offers (`host`: usable CPUs, bf16/int8 flags).

Torch-free and light: importing any module here pulls in pydantic and numpy only (`zenoh_config` also needs
eclipse-zenoh), never FastAPI or ONNX Runtime, so clients and the trainer import it as they are.
"""
