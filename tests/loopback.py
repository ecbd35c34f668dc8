"""An HTTP client for the tests' loopback servers.

Each new httpx client loads the CA bundle (many CPU-milliseconds, seconds on a busy machine), and plain HTTP on
loopback never uses it: tests build one of these per poll loop or caller thread, never one per request.
"""

from __future__ import annotations

from typing import Any

import httpx


def loopback_client(**kwargs: Any) -> httpx.Client:
    return httpx.Client(verify=False, **{"timeout": 30.0, **kwargs})
