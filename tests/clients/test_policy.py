"""The shared interface's payload handling: what every transport sends and reads."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from clients.http import HttpConfig, parse_retry_after
from clients.policy import (
    SamplerSettings,
    as_observation_batch,
    build_request,
    error_message,
    parse_response,
)


def test_one_observation_becomes_a_batch_of_one() -> None:
    assert as_observation_batch([0.1, 0.2]).shape == (1, 2)
    assert as_observation_batch(np.zeros((3, 5))).dtype == np.float32


@pytest.mark.parametrize(
    ("observations", "words"),
    [
        ([], "shape [B, obs_dim]"),
        ([[0.0, float("nan")]], "row 0 column 1"),
        ([[0.0, 1.0], [2.0, float("inf")]], "row 1 column 1"),
        (np.zeros((2, 2, 2)), "shape [B, obs_dim]"),
        ([[1.0, 2.0], [3.0]], "one shape"),
    ],
)
def test_bad_observations_are_refused_before_sending(observations, words: str) -> None:
    with pytest.raises(ValueError, match=words.replace("[", r"\[").replace("]", r"\]")):
        as_observation_batch(observations)


def test_request_carries_only_the_settings_given() -> None:
    settings = SamplerSettings(eta_inv=2.0).merged(seed=7, steps=None)
    payload = build_request([[1.0, 2.0]], settings, request_id="c-1")
    assert payload == {"observations": [[1.0, 2.0]], "eta_inv": 2.0, "seed": 7, "id": "c-1"}


def test_request_settings_are_checked_against_the_service_schema() -> None:
    with pytest.raises(ValueError, match="num_samples"):
        build_request([[1.0]], SamplerSettings(num_samples=0))


def test_response_parses_to_arrays() -> None:
    raw = {
        "actions": [[0.5, -0.5]],
        "returns": [0.25],
        "energies": [-1.0],
        "model": "m",
        "timing": {"queue_ms": 1.0, "sampler_ms": 2.0, "batch_rows": 3},
        "id": "x",
    }
    result = parse_response(raw, latency_ms=4.0)
    assert result.actions.shape == (1, 2) and result.returns.tolist() == [0.25]
    assert result.timing["batch_rows"] == 3 and result.id == "x" and result.latency_ms == 4.0
    with pytest.raises(ValueError):
        parse_response({"error": "no"})


def test_error_messages_are_read_from_every_shape() -> None:
    assert error_message({"error": "obs width 3, expected 2", "status": 422}) == "obs width 3, expected 2"
    assert error_message({"detail": [{"msg": "a"}, {"msg": "b"}]}) == "a; b"
    assert error_message("plain text") == "plain text"


def test_retry_after_reads_seconds_and_dates() -> None:
    assert parse_retry_after("2") == 2.0
    assert parse_retry_after(None) is None
    assert parse_retry_after("soon") is None
    assert parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT") == 0.0  # in the past: retry now


def test_http_config_refuses_a_url_without_scheme() -> None:
    with pytest.raises(ValueError, match="http://"):
        HttpConfig("127.0.0.1:8000")


def test_the_clients_import_neither_torch_nor_onnxruntime() -> None:
    code = (
        "import sys, clients.http, clients.zenoh_policy, clients.sim, clients.sim_cli, clients.controller, "
        "clients.local; print(sorted(m for m in ('torch', 'onnxruntime', 'fastapi', 'onnx') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
