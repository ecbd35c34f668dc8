"""The Zenoh session configuration the service and the clients open: a peer that listens and connects where
told. Explicit endpoints mean an explicit topology, so multicast scouting is off then (tests and robots never
discover, or get discovered by, strangers on the LAN)."""

from __future__ import annotations

import json
from collections.abc import Sequence

import zenoh

from service.protocol.keys import check_endpoint


def zenoh_config(
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    base: zenoh.Config | None = None,
    login: tuple[str, str] | None = None,
) -> zenoh.Config:
    """`base`: a config read from a file (access control, TLS, ...) that these settings are applied on.
    `login`: (user, password) this session presents to peers and routers that require Zenoh's usrpwd auth."""
    for endpoint in [*(connect or ()), *(listen or ())]:
        check_endpoint(endpoint)
    config = base if base is not None else zenoh.Config()
    config.insert_json5("mode", json.dumps("peer"))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect or listen:
        config.insert_json5("scouting/multicast/enabled", "false")
    if login is not None:
        user, password = login
        config.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return config
