"""Service settings: one pydantic-settings class. Every field has an `IRVS_*` environment twin (IRVS_MODEL,
IRVS_PORT, IRVS_MAX_BATCH, ...); command-line flags override the environment."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from service.protocol.card import ENERGY_QUANTILE_LEVELS
from service.protocol.keys import check_name


class ServiceSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="IRVS_", extra="forbid")

    # The ONNX file written by `trainer export`.
    model: Path
    # Served model name (URLs, Zenoh keys); defaults to the file's stem.
    name: str | None = None
    # HTTP bind address and port (loopback unless told otherwise).
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    # Zenoh endpoints to listen on / connect to (e.g. tcp/127.0.0.1:7447); none: Zenoh's defaults (peer mode).
    zenoh_listen: Annotated[list[str], NoDecode] = Field(default_factory=list)
    zenoh_connect: Annotated[list[str], NoDecode] = Field(default_factory=list)
    # Zenoh's own access control (separate from the HTTP API key; see docs/deploy.md): a Zenoh config file (JSON5)
    # the service's settings are applied on (ACL rules under access_control, TLS under transport/link/tls, ...);
    # the peers allowed to connect ("user:password" lines); the credentials this service presents (to a router
    # that requires them); TLS certificate, key and CA for tls/ endpoints; and, with --api-key and no users file,
    # peers must log in as user "irvs" with the API key as password (the image turns this on).
    zenoh_config: Path | None = None
    zenoh_users_file: Path | None = None
    zenoh_user: str | None = None
    zenoh_password: SecretStr | None = None
    zenoh_tls_cert: Path | None = None
    zenoh_tls_key: Path | None = None
    zenoh_tls_ca: Path | None = None
    zenoh_require_login: bool = False
    # Turn the Zenoh channel off entirely.
    no_zenoh: bool = False
    # Most observation rows merged into one sampler call (and the most one request may send).
    max_batch: int = Field(default=64, ge=1)
    # How long the first request of a batch waits for others to join it.
    max_delay_ms: float = Field(default=2.0, ge=0)
    # A request with deadline_ms waits up to this fraction of its time left (at least max_delay_ms) for others to
    # share its sampler call: merged answers leave together, instead of calls cut short one after another.
    deadline_window: float = Field(default=0.25, ge=0, lt=1)
    # Requests waiting for the sampler; past this, answers are 503 with Retry-After at once.
    queue_limit: int = Field(default=256, ge=1)
    # With a key, every endpoint but the health probes needs `Authorization: Bearer KEY`.
    api_key: SecretStr | None = None
    # Cores the sampler may use (None: service.protocol.host.available_cores, affinity mask capped by the cgroup quota).
    threads: int | None = Field(default=None, ge=1)
    # Precision of the energy graph: fp32, bf16 (OpenVINO on AMX/AVX512_BF16), int8, or auto (fp32 and each one the
    # model card validated that this machine runs are timed at load, the fastest measured is served; fp32 when the
    # card validates none). See service.backends.
    precision: Literal["fp32", "bf16", "int8", "auto"] = "auto"
    # Where the graph runs: cpu, cuda (ONNX Runtime's CUDA provider, TensorRT first where present; the `gpu`
    # extra), or auto (cuda when ONNX Runtime offers it, else cpu). See service.backends.choose_device.
    device: Literal["auto", "cpu", "cuda"] = "auto"
    # Largest accepted request body (413 past it).
    max_body_bytes: int = Field(default=4 * 1024 * 1024, ge=1024)
    # Seconds a client is told to wait after a 503.
    retry_after_s: int = Field(default=1, ge=1)
    # One shutdown deadline (SIGTERM): everything accepted is answered, or 503 once this many seconds have passed.
    # Keep it below the orchestrator's grace period minus any preStop pause (the manifests: 45 s - 5 s > 30 s + 2 s).
    drain_timeout_s: float = Field(default=30.0, gt=0)
    # Largest work one request may ask for, in GFLOP (rows x chains x (steps + 1) x FLOPs per chain-step from the
    # card's net size); past it the request is refused with 422. The default request of any preset is far below.
    max_work_gflop: float = Field(default=5000.0, gt=0)
    # /readyz answers 503 while the queue's estimated wait (queued work / measured sampler throughput) exceeds this.
    max_queue_wait_s: float = Field(default=10.0, gt=0)
    # Warm starts (service.sessions): memory for the kept chains of client sessions (0: off), their time to live
    # after a session's last request, and the fraction of a warm request's chains that start from them.
    session_mb: float = Field(default=64.0, ge=0)
    session_ttl_s: float = Field(default=60.0, gt=0)
    session_keep: float = Field(default=0.5, gt=0, le=1)
    # Out-of-distribution flag: an answer's row is flagged (`ood`) when its chosen action's energy lies beyond this
    # quantile of the training energies the card records (one of service.protocol.card.ENERGY_QUANTILE_LEVELS); 0: off.
    ood_quantile: float = Field(default=0.99, ge=0, lt=1)
    # Connection hygiene (HTTP): seconds to send the request line and headers, to send the body, and to stay idle
    # on a keep-alive connection; the most open connections (past it the oldest one still sending headers is
    # closed, or the new one is refused with 503); the largest request head.
    header_timeout_s: float = Field(default=10.0, gt=0)
    body_timeout_s: float = Field(default=30.0, gt=0)
    keep_alive_s: float = Field(default=5.0, gt=0)
    max_connections: int = Field(default=1000, ge=8)
    max_header_bytes: int = Field(default=16 * 1024, ge=1024)
    log_level: str = "info"

    @model_validator(mode="after")
    def _resolve_name(self) -> ServiceSettings:
        if self.name is None:
            self.name = self.model.stem
        check_name(self.name, hint="pass --name with a name that does; ")
        return self

    @field_validator("ood_quantile")
    @classmethod
    def _recorded_level(cls, value: float) -> float:
        if value and not any(abs(value - level) < 1e-9 for level in ENERGY_QUANTILE_LEVELS):
            raise ValueError(
                f"must be 0 (off) or a level model cards record: {', '.join(f'{x:g}' for x in ENERGY_QUANTILE_LEVELS)}"
            )
        return value

    @field_validator("api_key")
    @classmethod
    def _usable_key(cls, value: SecretStr | None) -> SecretStr | None:
        # An empty key would admit `Authorization: Bearer ` (anyone); spaces at its ends could never match, since
        # the header's token is stripped.
        key = None if value is None else value.get_secret_value()
        if key is not None and (not key.strip() or key != key.strip()):
            raise ValueError(
                "is empty or starts or ends with whitespace; pass a key of visible characters, or leave it "
                "(and IRVS_API_KEY) unset to serve without one"
            )
        return value

    @field_validator("zenoh_listen", "zenoh_connect", mode="before")
    @classmethod
    def _split_endpoints(cls, value: object) -> object:
        # IRVS_ZENOH_CONNECT="tcp/a:7447,tcp/b:7447" as well as a JSON list.
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @property
    def served_name(self) -> str:
        return self.name or self.model.stem
