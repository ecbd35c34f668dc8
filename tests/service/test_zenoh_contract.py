"""A raw Zenoh peer written from docs/zenoh.md alone (no irvs import: key strings, payloads and fields as the
document spells them) gets actions and errors over pub-sub and query, and survives hostile payloads."""

from __future__ import annotations

import json
import queue

import zenoh
from pydantic import SecretStr

from tests.service.conftest import free_port, live_server, zenoh_get


def _session(endpoint: str) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


def test_a_raw_peer_following_the_document_gets_actions_and_errors(tiny_models):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # A 1 MB payload bound, so the oversized payload below is 1.2 MB: at the default 4 MiB bound its 5 MB payload
    # stalled the Zenoh link itself on a loaded machine (nothing after it was delivered within 300 s).
    with live_server(
        tiny_models["irvs"], no_zenoh=False, zenoh_listen=[endpoint], name="m", max_body_bytes=1_000_000
    ) as server:
        session = _session(endpoint)
        try:
            # Wait until the service is reachable: a get on irvs/<name>/model answers with the card.
            replies = zenoh_get(session, "irvs/m/model")
            assert replies and replies[0].ok is not None
            card = json.loads(replies[0].ok.payload.to_string())
            assert card["obs_dim"] == 2
            row = [0.0] * card["obs_dim"]

            # Query mode: the reply is the answer, or an error reply carrying the error.
            reply = list(
                session.get("irvs/m/act", payload=json.dumps({"observations": [row], "seed": 7}), timeout=60)
            )[0]
            answer = json.loads(reply.ok.payload.to_string())
            assert str(reply.ok.encoding).startswith("application/json")
            assert len(answer["actions"]) == 1 and len(answer["actions"][0]) == card["act_dim"]
            assert answer["model"] == "m"
            assert set(answer["timing"]) == {"queue_ms", "sampler_ms", "batch_rows", "steps", "warm_rows"}
            assert answer["timing"]["warm_rows"] is None  # no session in the payload
            assert all(isinstance(e, float) for e in answer["energies"])
            assert len(answer["ood"]) == 1 and isinstance(answer["ood"][0], bool)
            reply = list(
                session.get("irvs/m/act", payload=json.dumps({"observations": [row + [1.0]]}), timeout=60)
            )[0]
            error = json.loads(reply.err.payload.to_string())
            assert error["status"] == 422 and "obs_dim" in error["error"]

            # Pub-sub: subscribe to act/<client> and error/<client>, then put on obs/<client> with ids.
            got: queue.Queue = queue.Queue()
            subs = [
                session.declare_subscriber(f"irvs/m/{kind}/robot-1", lambda s, k=kind: got.put((k, s.payload.to_string())))
                for kind in ("act", "error")
            ]  # fmt: skip
            # The subscriptions have reached the service once a probe put is answered on them.
            probe = json.dumps({"id": "probe", "observations": [row]}).encode()
            for _ in range(120):
                session.put("irvs/m/obs/robot-1", probe)
                try:
                    got.get(timeout=0.5)
                    break
                except queue.Empty:
                    pass
            else:
                raise AssertionError("no answer to a probe on the subscribed keys")
            hostile = [
                ("deep", b'{"observations":' + b"[" * 100_000 + b"]" * 100_000 + b"}"),
                ("big", b'{"id": "big", "observations": [[' + b"0.0," * 300_000 + b"0.0]]}"),
                ("junk", b"\xff\xfe not json"),
                ("e1", json.dumps({"id": "e1", "observations": [row], "steps": -1}).encode()),
                ("a1", json.dumps({"id": "a1", "observations": [row, row], "seed": 7}).encode()),
            ]
            for _, payload in hostile:
                session.put("irvs/m/obs/robot-1", payload)
            seen = {}
            while len(seen) < len(hostile):
                try:
                    # A hang guard: the 5 MB payload's answer can take long on a loaded machine.
                    kind, text = got.get(timeout=300)
                except queue.Empty:
                    raise AssertionError(f"only {len(seen)} answers: {seen}") from None
                body = json.loads(text)
                if body.get("id") != "probe":  # a late answer to an extra probe
                    seen[body.get("id") or f"anon-{len(seen)}"] = (kind, body)
            assert seen["a1"][0] == "act" and len(seen["a1"][1]["actions"]) == 2
            assert seen["e1"][0] == "error" and seen["e1"][1]["status"] == 422
            errors = [body for kind, body in seen.values() if kind == "error"]
            assert len(errors) == 4 and all(e["status"] == 422 and e["error"] for e in errors)
            assert any("too deep" in e["error"] for e in errors)
            assert any("exceeds" in e["error"] and "bytes" in e["error"] for e in errors)
            for sub in subs:
                sub.undeclare()
        finally:
            session.close()
        # The service logged no traceback for any of it and still serves HTTP.
        with server.client() as client:
            assert client.post("/act", json={"observations": [row]}).status_code == 200


def test_with_an_api_key_zenoh_peers_must_log_in_with_it(tiny_models):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with live_server(
        tiny_models["bc"], no_zenoh=False, zenoh_listen=[endpoint], name="m", api_key="s3cret",
        zenoh_require_login=True,
    ):  # fmt: skip
        request = json.dumps({"observations": [[0.0, 0.0]]})
        answers = {}
        for who, user, password in (
            ("anonymous", None, None),
            ("wrong", "irvs", "nope"),
            ("irvs", "irvs", "s3cret"),
        ):
            config = zenoh.Config()
            config.insert_json5("connect/endpoints", json.dumps([endpoint]))
            config.insert_json5("scouting/multicast/enabled", "false")
            if user is not None:
                config.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
                config.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
            session = zenoh.open(config)
            try:
                # The logged-in peer may need a moment to meet the service (more when loaded): asked again
                # while no reply comes; the others are asked once.
                replies = (
                    zenoh_get(session, "irvs/m/act", request)
                    if who == "irvs"
                    else list(session.get("irvs/m/act", payload=request, timeout=1))
                )
                answers[who] = sum(r.ok is not None for r in replies)
            finally:
                session.close()
        assert answers == {"anonymous": 0, "wrong": 0, "irvs": 1}


def test_zenoh_settings_a_config_file_and_the_open_warning(tiny_models, tmp_path, caplog):
    from service.settings import ServiceSettings
    from service.zenoh_channel import service_zenoh_config, warn_if_open

    acl = tmp_path / "zenoh.json5"
    acl.write_text('{ access_control: { enabled: true, default_permission: "deny" } }')
    settings = ServiceSettings(model=tiny_models["bc"], zenoh_config=acl, zenoh_listen=["tcp/0.0.0.0:7447"])
    with service_zenoh_config(settings) as (config, closed):
        pass
    assert json.loads(config.get_json("access_control/default_permission")) == "deny"
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert not closed
    with caplog.at_level("WARNING"):
        warn_if_open(settings, closed)
        warn_if_open(settings.model_copy(update={"zenoh_listen": ["tcp/127.0.0.1:7447"]}), False)
    warnings = [r.getMessage() for r in caplog.records if "zenoh is open" in r.getMessage()]
    assert len(warnings) == 1 and "0.0.0.0" in warnings[0]
    # With the API key and --zenoh-require-login, the listener needs a login; the service presents none itself.
    keyed = settings.model_copy(update={"api_key": SecretStr("k"), "zenoh_require_login": True})
    with service_zenoh_config(keyed) as (config, closed):
        pass
    assert closed and json.loads(config.get_json("transport/auth/usrpwd/user")) in (None, "")


def test_the_api_key_never_reaches_a_file_while_serving_or_after_sigterm(tiny_models, tmp_path):
    import signal

    from tests.service.test_cli import _start, _wait_ready

    key = "k-" + tmp_path.name
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()

    def files_holding_the_key() -> list[str]:
        return [str(p) for p in tmp_path.rglob("*") if p.is_file() and key.encode() in p.read_bytes()]

    proc = _start(
        "--model", str(tiny_models["bc"]), "--port", str(port), "--name", "m", "--api-key", key,
        "--zenoh-require-login", "--zenoh-listen", endpoint,
        env={"TMPDIR": str(tmp_path)},  # where a temp file for the key would go
    )  # fmt: skip
    try:
        _wait_ready(proc, f"http://127.0.0.1:{port}")
        assert files_holding_the_key() == []
        # The key still logs a peer in.
        config = zenoh.Config()
        config.insert_json5("connect/endpoints", json.dumps([endpoint]))
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("transport/auth/usrpwd/user", json.dumps("irvs"))
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(key))
        session = zenoh.open(config)
        try:
            assert zenoh_get(session, "irvs/m/model")[0].ok is not None
        finally:
            session.close()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-2000:]
    assert files_holding_the_key() == []
