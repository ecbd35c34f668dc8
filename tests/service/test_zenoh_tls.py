"""Zenoh over TLS (`--zenoh-tls-cert`, `--zenoh-tls-key` on a tls/ listen endpoint) against real peers: a peer
that trusts the certificate's CA gets the HTTP answer; a peer that does not, or that speaks plain TCP to the
port, gets no reply at all. The CA and certificate are made here with the openssl command-line tool."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
import zenoh

from tests.service.conftest import free_port, live_server, zenoh_get

openssl = shutil.which("openssl")
pytestmark = pytest.mark.skipif(openssl is None, reason="needs the openssl command-line tool")

SERVER_EXTENSIONS = """subjectAltName=DNS:localhost,IP:127.0.0.1
basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth
"""


def _openssl(*args: str, cwd: Path) -> None:
    done = subprocess.run([openssl, *args], cwd=cwd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr


def _ca_and_certificate(folder: Path, name: str) -> tuple[Path, Path, Path]:
    """A CA (P-256) and a server certificate it signs for localhost and 127.0.0.1: (ca.pem, cert, key)."""
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", f"{name}-ca.key", "-out", f"{name}-ca.pem", "-days", "2",
             "-subj", f"/CN={name} test CA", "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=folder)  # fmt: skip
    _openssl(
        "req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", "/CN=localhost", cwd=folder
    )
    (folder / "server.ext").write_text(SERVER_EXTENSIONS)
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{name}-ca.pem", "-CAkey", f"{name}-ca.key",
             "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", "server.ext", cwd=folder)  # fmt: skip
    return folder / f"{name}-ca.pem", folder / f"{name}.pem", folder / f"{name}.key"


def _peer(endpoint: str, ca: Path | None) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    if ca is not None:
        config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca)))
    return zenoh.open(config)


def test_zenoh_over_tls_answers_only_peers_that_trust_the_certificate(tiny_models, tmp_path):
    ca, cert, key = _ca_and_certificate(tmp_path, "irvs")
    other_ca, _, _ = _ca_and_certificate(tmp_path, "other")
    port = free_port()
    request = {"observations": [[0.1, 0.2]], "seed": 4}
    with live_server(
        tiny_models["irvs"], no_zenoh=False, zenoh_listen=[f"tls/localhost:{port}"], name="m",
        zenoh_tls_cert=cert, zenoh_tls_key=key,
    ) as server:  # fmt: skip
        with server.client() as client:
            want = client.post("/act", json=request).json()["actions"]
        # A peer that trusts the CA, by name and by address (the certificate names both), gets the HTTP answer.
        for endpoint in (f"tls/localhost:{port}", f"tls/127.0.0.1:{port}"):
            session = _peer(endpoint, ca)
            try:
                replies = zenoh_get(session, "irvs/m/act", json.dumps(request))
            finally:
                session.close()
            assert len(replies) == 1 and replies[0].ok is not None, endpoint
            assert json.loads(replies[0].ok.payload.to_string())["actions"] == want
        # Peers that cannot finish a TLS handshake with the service, which has just answered, never reach it: no
        # reply, ok or error (a check that only a reply can fail; it cannot fail by being slow).
        for endpoint, trusted in (
            (f"tls/localhost:{port}", other_ca),
            (f"tls/localhost:{port}", None),  # the system's roots only
            (f"tcp/127.0.0.1:{port}", None),
        ):
            session = _peer(endpoint, trusted)
            try:
                replies = list(session.get("irvs/m/act", payload=json.dumps(request), timeout=10))
            finally:
                session.close()
            assert replies == [], (endpoint, trusted)


def test_the_service_reaches_a_tls_router_through_zenoh_tls_ca(tiny_models, tmp_path):
    ca, cert, key = _ca_and_certificate(tmp_path, "router")
    endpoint = f"tls/localhost:{free_port()}"
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("router"))
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/link/tls/listen_certificate", json.dumps(str(cert)))
    config.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(key)))
    router = zenoh.open(config)
    request = {"observations": [[0.3, -0.2]], "seed": 9}
    try:
        with live_server(
            tiny_models["irvs"], no_zenoh=False, zenoh_connect=[endpoint], name="m", zenoh_tls_ca=ca,
            zenoh_listen=[f"tcp/127.0.0.1:{free_port()}"],
        ) as server:  # fmt: skip
            with server.client() as client:
                want = client.post("/act", json=request).json()["actions"]
            # The router's own session asks: the query travels the service's TLS link to the router.
            replies = zenoh_get(router, "irvs/m/act", json.dumps(request))
            assert len(replies) == 1 and replies[0].ok is not None
            assert json.loads(replies[0].ok.payload.to_string())["actions"] == want
    finally:
        router.close()
