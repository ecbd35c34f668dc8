"""The OpenAPI document tells the truth: schemathesis (`st run --checks all`, every check it has) finds no
failure against a real server, on bounded, deterministic examples."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.service.conftest import live_server


def _st() -> str:
    found = shutil.which("st") or str(Path(sys.executable).with_name("st"))
    if not Path(found).exists():
        pytest.skip("schemathesis is not installed (the dev extra has it)")
    return found


def test_schemathesis_checks_all_finds_nothing(tiny_models, tmp_path):
    st = _st()
    # One row per request keeps the largest request the schema allows (4096 chains x 1000 steps) short on the
    # tiny net, so no check waits on the sampler.
    with live_server(tiny_models["irvs"], max_batch=1, api_key="s3cret") as server:
        proc = subprocess.run(
            [
                st, "run", f"{server.url}/openapi.json", "--checks", "all", "--max-examples", "10",
                "--generation-deterministic", "--header", "Authorization: Bearer s3cret", "--no-color",
                # A hang guard, not a speed bar: schemathesis' 10 s default failed heavy (2,000+ chain) requests
                # on a loaded 2-core machine.
                "--request-timeout", "120",
                # Its response-time check is a speed bar (10 s by default, failed by one 2,400-chain request on a
                # loaded machine): here only a hang guard, as the timeout above.
                "--max-response-time", "120",
            ],
            capture_output=True, text=True, timeout=900, cwd=tmp_path,
        )  # fmt: skip
        tail = proc.stdout[-6000:]
        assert proc.returncode == 0, tail
        assert "failures" not in tail.splitlines()[-1] or " 0 failures" in tail, tail
        # The server never sent a traceback or a 500, and kept serving.
        with server.client(headers={"Authorization": "Bearer s3cret"}) as client:
            text = client.get("/metrics").text
            assert 'status="500"' not in text
            assert client.get("/healthz").status_code == 200
