"""The model-name rule, the Zenoh endpoint rule and the Zenoh key expressions of a served model (the service
client addresses them; nothing else spells a key).

    irvs/<name>/obs/<client>    a sim or robot publishes an ActRequest (JSON, the HTTP /act schema)
    irvs/<name>/act/<client>    the service publishes the ActResponse
    irvs/<name>/error/<client>  ... or an ErrorResponse when the payload cannot be served
    irvs/<name>/act             queryable: a get() with an ActRequest payload gets the ActResponse as its reply
                                (an error reply carrying an ErrorResponse when it cannot be served)
    irvs/<name>/model           queryable: the model card (JSON, as GET /v1/model)
"""

from __future__ import annotations

import re
from dataclasses import dataclass

# A model name or client id is one chunk of a URL path and of a key expression.
NAME_PATTERN = re.compile(r"[A-Za-z0-9._-]+")
NAME_CHARS = "letters, digits, '-', '_' or '.'"

# Zenoh payloads past this size are refused without parsing (the HTTP body limit's twin).
MAX_PAYLOAD_BYTES = 4 * 1024 * 1024


def check_name(name: str, what: str = "model name", hint: str = "") -> str:
    """`name` when it can be used in URLs and Zenoh keys, else ValueError in one sentence."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise ValueError(
            f"{what} {name!r} cannot be used in URLs and Zenoh keys; {hint}use only {NAME_CHARS}"
        )
    return name


@dataclass(frozen=True)
class ZenohKeys:
    """The key expressions of the model served under `name` (client ids follow the name rule: `check_name`)."""

    name: str

    def __post_init__(self) -> None:
        check_name(self.name)

    @property
    def root(self) -> str:
        return f"irvs/{self.name}"

    @property
    def query(self) -> str:
        """The request-reply queryable."""
        return f"{self.root}/act"

    @property
    def model(self) -> str:
        """The model card's queryable."""
        return f"{self.root}/model"

    @property
    def all_obs(self) -> str:
        """What the service subscribes to: every client's observations."""
        return f"{self.root}/obs/*"

    def obs(self, client: str) -> str:
        return f"{self.root}/obs/{client}"

    def act(self, client: str) -> str:
        return f"{self.root}/act/{client}"

    def error(self, client: str) -> str:
        return f"{self.root}/error/{client}"

    def client_of(self, key: str) -> str:
        """The client id in an obs key the service received a sample on."""
        return str(key).rsplit("/", 1)[-1]


# Zenoh's link protocols (an endpoint is <protocol>/<address>[?<metadata>][#<config>]).
PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
# Those whose address is host:port.
_HOST_PORT = ("tcp", "udp", "tls", "quic", "ws")


def check_endpoint(endpoint: str) -> str:
    """`endpoint` if Zenoh can use it, else ValueError in one sentence (Zenoh's own refusal is a line of Rust
    source paths)."""
    protocol, slash, rest = endpoint.partition("/")
    if not slash:
        hint = f"; write tcp/{endpoint}" if ":" in endpoint else ", e.g. tcp/127.0.0.1:7447"
        raise ValueError(f"Zenoh endpoint {endpoint!r} names no protocol{hint}")
    if protocol not in PROTOCOLS:
        raise ValueError(
            f"Zenoh endpoint {endpoint!r} has protocol {protocol!r}; use one of {', '.join(PROTOCOLS)}, "
            "e.g. tcp/127.0.0.1:7447"
        )
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if protocol in _HOST_PORT:
        host, colon, port = address.rpartition(":")
        if not colon or not host or not port.isdigit() or int(port) > 65535:
            raise ValueError(
                f"Zenoh endpoint {endpoint!r} needs host:port after {protocol}/ with a port from 0 to 65535, "
                f"e.g. {protocol}/127.0.0.1:7447"
            )
    elif not address:
        raise ValueError(f"Zenoh endpoint {endpoint!r} has no address after {protocol}/")
    return endpoint
