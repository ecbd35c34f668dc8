"""Service settings: one pydantic-settings class. Every field has an `IRVS_*` environment twin (IRVS_MODEL,
IRVS_PORT, IRVS_MAX_BATCH, ...) and a flag made from it; command-line flags override the environment."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from service.protocol.card import OOD_LEVELS
from service.protocol.keys import check_endpoint, check_name
from service.protocol.ood import OOD_SIGMA
from service.repository.policy import VersionPolicy


class ServiceSettings(BaseSettings):
    """Every setting of `irvs-service`, written once: its type, bounds, default and description. The command
    line (`service.cli`) is generated from these fields (a flag per field, the description as its help) and each
    field reads its `IRVS_*` environment variable; `metavar` names the flag's value in the help."""

    model_config = SettingsConfigDict(env_prefix="IRVS_", extra="forbid")

    model: Path | None = Field(
        default=None,
        description="ONNX file written by `trainer export`, served as version 1 of one model (or --model-repository)",
        json_schema_extra={"metavar": "FILE"},
    )
    name: str | None = Field(
        default=None, description="served model name in URLs and Zenoh keys; none: the model file's stem"
    )
    # The model repository: service.repository (layout: service.protocol.repository).
    model_repository: Path | None = Field(
        default=None,
        description="a folder of models in Triton's layout (DIR/NAME/VERSION/model.onnx, DIR/NAME/config.json) "
        "and/or flat NAME.onnx files (version 1), each model served under its name (instead of --model)",
        json_schema_extra={"metavar": "DIR"},
    )
    model_control_mode: Literal["none", "poll", "explicit"] = Field(
        default="none",
        description="none: load what the repository holds at start, nothing after (load/unload calls refused); "
        "poll: follow the folder every --repository-poll-s and take load/unload calls (a model unloaded by a call "
        "stays unloaded until a load call); explicit: load only what load calls (and --load-model) name",
    )
    repository_poll_s: float = Field(
        default=1.0,
        gt=0,
        description="seconds between looks at the repository folder (--model-control-mode poll)",
        json_schema_extra={"metavar": "S"},
    )
    repository_settle_s: float = Field(
        default=0.5,
        ge=0,
        description="a new model file is loaded once it has not changed for this long (a copy in progress is "
        "left alone)",
        json_schema_extra={"metavar": "S"},
    )
    version_policy: str = Field(
        default="latest:1",
        description="versions served of a model whose config.json does not say: latest, latest:N, all, or "
        "specific:V1,V2 (Triton's version_policy)",
        json_schema_extra={"metavar": "POLICY"},
    )
    load_model: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="with --model-control-mode explicit: a model loaded at start ('*': every one)",
        json_schema_extra={"metavar": "NAME"},
    )
    max_models: int | None = Field(
        default=None,
        ge=1,
        description="most models with a loaded version at once; a load past it is refused with the reason; "
        "none: no bound",
        json_schema_extra={"metavar": "N"},
    )
    max_model_mb: float | None = Field(
        default=None,
        gt=0,
        description="most memory the loaded versions' graphs may take (the model file's size per engine that "
        "holds its weights); a load past it is refused with the reason, and a swap holds both versions until "
        "the old one has drained; none: no bound",
        json_schema_extra={"metavar": "MB"},
    )
    host: str = Field(default="127.0.0.1", description="HTTP bind address (loopback unless told otherwise)")
    port: int = Field(default=8000, ge=0, le=65535, description="HTTP port")
    health_port: int | None = Field(
        default=None,
        ge=0,
        le=65535,
        description="a second HTTP port for the health probes alone (/healthz, /readyz, /v2/health/live, "
        "/v2/health/ready), served on a thread and socket of their own, so no flood on the main port delays "
        "them (the image and manifests probe 8001); none: the probes answer on the main port only (they always "
        "do there too)",
        json_schema_extra={"metavar": "PORT"},
    )
    zenoh_listen: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447; none: Zenoh's defaults (peer mode)",
        json_schema_extra={"metavar": "ENDPOINT"},
    )
    zenoh_connect: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Zenoh endpoint (router or peer) to connect to",
        json_schema_extra={"metavar": "ENDPOINT"},
    )
    # Zenoh's own access control is separate from the HTTP API key (docs/deploy.md).
    zenoh_config: Path | None = Field(
        default=None,
        description="a Zenoh config file (JSON5) the settings here are applied on: ACL rules (access_control), "
        "TLS (transport/link/tls), anything Zenoh configures",
        json_schema_extra={"metavar": "FILE"},
    )
    zenoh_users_file: Path | None = Field(
        default=None,
        description="peers allowed to connect, one 'user:password' line each (Zenoh user/password authentication)",
        json_schema_extra={"metavar": "FILE"},
    )
    zenoh_user: str | None = Field(
        default=None,
        description="the user this service logs in as (to a router that requires it)",
        json_schema_extra={"metavar": "USER"},
    )
    zenoh_password: SecretStr | None = Field(
        default=None,
        description="its password (better in the environment than on the command line)",
        json_schema_extra={"metavar": "PASSWORD"},
    )
    zenoh_tls_cert: Path | None = Field(
        default=None,
        description="TLS certificate for tls/ listen endpoints",
        json_schema_extra={"metavar": "FILE"},
    )
    zenoh_tls_key: Path | None = Field(
        default=None, description="its private key", json_schema_extra={"metavar": "FILE"}
    )
    zenoh_tls_ca: Path | None = Field(
        default=None,
        description="CA certificate peers' certificates are checked against",
        json_schema_extra={"metavar": "FILE"},
    )
    zenoh_require_login: bool = Field(
        default=False,
        description="with --api-key and no --zenoh-users-file: Zenoh peers log in as user 'irvs' with the API "
        "key as password (the image turns this on)",
    )
    no_zenoh: bool = Field(default=False, description="serve HTTP only, no Zenoh channel")
    max_batch: int = Field(
        default=64,
        ge=1,
        description="most observation rows merged into one sampler call (and the most one request may send)",
        json_schema_extra={"metavar": "ROWS"},
    )
    max_delay_ms: float = Field(
        default=2.0,
        ge=0,
        description="how long the first request of a batch waits for others to join it",
        json_schema_extra={"metavar": "MS"},
    )
    deadline_window: float = Field(
        default=0.25,
        ge=0,
        lt=1,
        description="a request with deadline_ms waits up to this fraction of its time left (at least "
        "--max-delay-ms) for others to share its sampler call, so merged answers leave together instead of calls "
        "cut short one after another (0: --max-delay-ms only)",
        json_schema_extra={"metavar": "FRACTION"},
    )
    queue_limit: int = Field(
        default=256,
        ge=1,
        description="requests waiting for the sampler; past this, answers are 503 with Retry-After at once",
        json_schema_extra={"metavar": "N"},
    )
    api_key: SecretStr | None = Field(
        default=None,
        description="require `Authorization: Bearer KEY` on every endpoint but the health probes",
        json_schema_extra={"metavar": "KEY"},
    )
    threads: int | None = Field(
        default=None,
        ge=1,
        description="cores the sampler may use: ONNX Runtime intra-op threads for small blocks, concurrent row "
        "tiles for large ones; none: the CPUs this process may run on, capped by a cgroup CPU quota such as "
        "docker --cpus",
        json_schema_extra={"metavar": "N"},
    )
    # The choice and its timings: service.backends.choose_precision.
    precision: Literal["fp32", "bf16", "int8", "auto"] = Field(
        default="auto",
        description="arithmetic of the energy graph: fp32 (ONNX Runtime), bf16 (OpenVINO on a CPU with AMX or "
        "AVX512_BF16), int8 (quantised), or auto: fp32 and every precision the model card validated that this "
        "machine runs are timed at load and the fastest measured is served (fp32 when the card validates none); "
        "the log says what was chosen and each timing",
    )
    # service.backends.choose_device.
    device: Literal["auto", "cpu", "cuda"] = Field(
        default="auto",
        description="where the energy graph runs: cpu, cuda (an NVIDIA GPU through ONNX Runtime's CUDA execution "
        "provider, TensorRT first where present; needs pip install 'irvs[gpu]'), or auto: cuda when ONNX Runtime "
        "offers it, else cpu; the log says which and why",
    )
    max_body_bytes: int = Field(
        default=4 * 1024 * 1024,
        ge=1024,
        description="largest accepted request body, 413 past it",
        json_schema_extra={"metavar": "BYTES"},
    )
    retry_after_s: int = Field(
        default=1,
        ge=1,
        description="seconds a client is told to wait after a 503",
        json_schema_extra={"metavar": "S"},
    )
    drain_timeout_s: float = Field(
        default=30.0,
        gt=0,
        description="the one shutdown deadline: on SIGTERM everything accepted is served, or answered 503 once "
        "this many seconds have passed; keep it below the orchestrator's grace period minus any preStop pause "
        "(the manifests: 45 s - 5 s > 30 s + 2 s)",
        json_schema_extra={"metavar": "S"},
    )
    max_work_gflop: float = Field(
        default=5000.0,
        gt=0,
        description="largest sampling work one request may ask for: rows x chains x (steps + 1) x FLOPs per "
        "chain-step (from the card's net size); past it 422. The default request of any preset is far below",
        json_schema_extra={"metavar": "GFLOP"},
    )
    max_work_s: float = Field(
        default=60.0,
        gt=0,
        description="largest sampling work one request may ask for in seconds on this service (its rows, "
        "chains and steps at the per-evaluation overhead and FLOP rate measured at start-up); past it 422",
        json_schema_extra={"metavar": "S"},
    )
    max_queued_work_s: float = Field(
        default=60.0,
        gt=0,
        description="most seconds of work the queue holds (at the measured rate); a request that would take it "
        "past is answered 503 with Retry-After (a lone request is always queued)",
        json_schema_extra={"metavar": "S"},
    )
    max_queue_wait_s: float = Field(
        default=10.0,
        gt=0,
        description="/readyz answers 503 while the queue's estimated wait (queued work / measured sampler "
        "throughput) exceeds this",
        json_schema_extra={"metavar": "S"},
    )
    # Warm starts: service.sessions.
    session_mb: float = Field(
        default=64.0,
        ge=0,
        description="memory for warm-start chains of client sessions (requests with a session id); "
        "past it the least recently used sessions are forgotten; 0 turns warm starts off",
        json_schema_extra={"metavar": "MB"},
    )
    session_ttl_s: float = Field(
        default=60.0,
        gt=0,
        description="a session's chains are forgotten this long after its last request",
        json_schema_extra={"metavar": "S"},
    )
    session_keep: float = Field(
        default=0.5,
        gt=0,
        le=1,
        description="fraction of a warm request's chains that start from its session's best chains; the rest "
        "start uniform",
        json_schema_extra={"metavar": "FRACTION"},
    )
    ood_quantile: float = Field(
        # Off unless asked: the energy net is trained by InfoNCE over actions at each state, which leaves each
        # state's energy level free (E(s, .) + c(s) has the same loss), so a chosen energy compared across states
        # says little about the state. bench.ood on kitchen.onnx: 1.0% of held-out states flagged at 0.995, but
        # 22% of the policy's own rollout states, 19% even at 0.999.
        default=0.0,
        ge=0,
        lt=1,
        description="flag an answer's row out of distribution (`ood`) when, at the card's sampler defaults, its "
        "chosen action's energy lies above this quantile of the training energies the model card records or "
        "below the one at 1 - this ("
        + ", ".join(f"{level:g}" for level in OOD_LEVELS)
        + "); 0 (the default): no energy check. The level of an energy net's energies at a state is not trained "
        "(only their differences over actions are), so this check also flags states that are merely new "
        "combinations: `bench.ood` measures both rates",
        json_schema_extra={"metavar": "LEVEL"},
    )
    ood_sigma: float = Field(
        default=OOD_SIGMA,
        ge=0,
        description="flag an answer's row out of distribution (`ood`) when an observation coordinate lies more "
        "than this many standard deviations outside the training data's range (the card's; a card without one: "
        "from its mean), whatever the energy says; 0: no observation check",
        json_schema_extra={"metavar": "SIGMAS"},
    )
    header_timeout_s: float = Field(
        default=10.0,
        gt=0,
        description="seconds to send the request line and headers",
        json_schema_extra={"metavar": "S"},
    )
    body_timeout_s: float = Field(
        default=30.0, gt=0, description="seconds to send the request body", json_schema_extra={"metavar": "S"}
    )
    min_body_rate: float = Field(
        default=1024.0,
        ge=0,
        description="bytes per second a request body must keep up after its first 2 s, or 408 and the "
        "connection closed (a body sent a byte at a time holds a connection for nothing); 0: no bound",
        json_schema_extra={"metavar": "BYTES_PER_S"},
    )
    keep_alive_s: float = Field(
        default=5.0,
        gt=0,
        description="idle seconds before a keep-alive connection closes",
        json_schema_extra={"metavar": "S"},
    )
    max_connections: int = Field(
        default=1000,
        ge=8,
        description="open HTTP connections; past it the longest-idle one (or one still sending its head) is "
        "closed, or the new one refused with 503",
        json_schema_extra={"metavar": "N"},
    )
    max_header_bytes: int = Field(
        default=16 * 1024,
        ge=1024,
        description="largest request head (request line and headers), 400 past it",
        json_schema_extra={"metavar": "BYTES"},
    )
    log_level: Literal["critical", "error", "warning", "info", "debug"] = Field(
        default="info", description="how much the log says"
    )
    access_log: bool = Field(
        default=False,
        description="one log line per HTTP request (uvicorn's access log); off by default: /metrics counts "
        "requests, and a line each would flood the terminal a client shares and the log under load",
    )

    @field_validator("log_level", mode="before")
    @classmethod
    def _lower_level(cls, value: object) -> object:
        # IRVS_LOG_LEVEL=DEBUG as well as debug.
        return value.lower() if isinstance(value, str) else value

    @model_validator(mode="after")
    def _resolve_name(self) -> ServiceSettings:
        if (self.model is None) == (self.model_repository is None):
            raise ValueError(
                "a model is required: pass --model FILE or --model-repository DIR (or set IRVS_MODEL or "
                "IRVS_MODEL_REPOSITORY)"
                if self.model is None
                else "pass --model FILE or --model-repository DIR, not both"
            )
        if self.model is None:
            if self.name is not None:
                raise ValueError(
                    "--name names the one model of --model; a repository's models are named by it"
                )
            return self
        if self.name is None:
            self.name = self.model.stem
        check_name(self.name, hint="pass --name with a name that does; ")
        return self

    @field_validator("version_policy")
    @classmethod
    def _policy(cls, value: str) -> str:
        return str(VersionPolicy.parse(value))

    @field_validator("load_model", mode="before")
    @classmethod
    def _split_names(cls, value: object) -> object:
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @field_validator("load_model")
    @classmethod
    def _names(cls, value: list[str]) -> list[str]:
        return [name if name == "*" else check_name(name) for name in value]

    @field_validator("ood_quantile")
    @classmethod
    def _recorded_level(cls, value: float) -> float:
        if value and not any(abs(value - level) < 1e-9 for level in OOD_LEVELS):
            raise ValueError(
                f"must be 0 (off) or a level model cards record both tails of: {', '.join(f'{x:g}' for x in OOD_LEVELS)}"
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

    @field_validator("zenoh_listen", "zenoh_connect")
    @classmethod
    def _usable_endpoints(cls, value: list[str]) -> list[str]:
        return [check_endpoint(endpoint) for endpoint in value]

    @property
    def served_name(self) -> str:
        """The one model's name (--model); "" for a repository."""
        return self.name or (self.model.stem if self.model is not None else "")
