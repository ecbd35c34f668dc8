"""Version policies, model configurations, states and the settle clock of the model repository."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.protocol.repository import FileStamp
from service.repository.config import ModelConfig
from service.repository.policy import VersionPolicy
from service.repository.states import ModelState, VersionStatus
from service.repository.watch import SettleClock


@pytest.mark.parametrize(
    ("text", "available", "chosen"),
    [
        ("latest", [1, 2, 3], [3]),
        ("latest:2", [3, 1, 2], [3, 2]),
        ("latest:5", [1, 2], [2, 1]),
        ("all", [2, 1, 7], [7, 2, 1]),
        ("specific:1,3", [1, 2, 3], [3, 1]),
        ("specific:9", [1, 2], []),
        ("latest", [], []),
    ],
)
def test_policies_select(text: str, available: list[int], chosen: list[int]):
    policy = VersionPolicy.parse(text)
    assert policy.select(available) == chosen
    assert VersionPolicy.parse(str(policy)) == policy
    assert VersionPolicy.from_triton(policy.to_triton()) == policy


@pytest.mark.parametrize(
    "text", ["newest", "latest:0", "latest:x", "all:2", "specific:", "specific:0", "specific:a"]
)
def test_bad_policy_text(text: str):
    with pytest.raises(ValueError, match="version policy"):
        VersionPolicy.parse(text)


def test_triton_forms():
    assert VersionPolicy.from_triton({"latest": {"num_versions": "2"}}) == VersionPolicy("latest", 2)
    assert VersionPolicy.from_triton({"latest": {}}) == VersionPolicy("latest", 1)
    assert VersionPolicy.from_triton({"specific": {"versions": ["1", 3]}}) == VersionPolicy(
        "specific", versions=(1, 3)
    )
    for bad in (
        {},
        {"latest": {"n": 1}},
        {"all": {"x": 1}},
        {"specific": {"versions": "1"}},
        [],
        {"latest": {"num_versions": True}},
    ):
        with pytest.raises(ValueError, match="version_policy"):
            VersionPolicy.from_triton(bad)


def test_model_config_reads_triton_fields():
    config = ModelConfig.from_json(
        json.dumps(
            {
                "name": "kitchen",
                "platform": "irvs-irvs",
                "version_policy": {"latest": {"num_versions": 2}},
                "dynamic_batching": {
                    "max_queue_delay_microseconds": 500,
                    "default_queue_policy": {"max_queue_size": 32},
                },
                "parameters": {
                    "max_work_gflop": {"string_value": "100"},
                    "max_work_s": {"string_value": "2.5"},
                    "max_batch_rows": {"string_value": "64"},
                },
            }
        ),
        "kitchen",
        "kitchen/config.json",
    )
    assert config.version_policy == VersionPolicy("latest", 2)
    assert config.overrides == {
        "max_delay_ms": 0.5,
        "queue_limit": 32,
        "max_work_gflop": 100.0,
        "max_work_s": 2.5,
    }
    assert ModelConfig.from_json("{}", "kitchen", "x") == ModelConfig()


@pytest.mark.parametrize(
    ("raw", "match"),
    [
        ("[", "not valid JSON"),
        ("[]", "JSON object"),
        ('{"version_polcy": {}}', "unknown configuration keys"),
        ('{"name": "maze"}', "names model 'maze'"),
        ('{"dynamic_batching": {"preferred_batch_size": [4]}}', "dynamic_batching may hold"),
        ('{"dynamic_batching": {"default_queue_policy": {"max_queue_size": 0}}}', "max_queue_size"),
        ('{"dynamic_batching": {"max_queue_delay_microseconds": -1}}', "finite number"),
        ('{"parameters": {"threads": {"string_value": "2"}}}', "unknown parameters"),
        ('{"parameters": {"max_work_gflop": {"string_value": "lots"}}}', "must be a number"),
    ],
)
def test_bad_model_config(raw: str, match: str):
    with pytest.raises(ValueError, match=match) as info:
        ModelConfig.from_json(raw, "kitchen", "kitchen/config.json")
    assert str(info.value).startswith("kitchen/config.json") and "\n" not in str(info.value)


def test_index_entries():
    assert VersionStatus("m", 2, ModelState.READY).index_entry() == {
        "name": "m",
        "version": "2",
        "state": "READY",
    }
    entry = VersionStatus("m", 3, ModelState.UNAVAILABLE, "unloaded").index_entry()
    assert entry == {"name": "m", "version": "3", "state": "UNAVAILABLE", "reason": "unloaded"}


def test_settle_clock(tmp_path: Path):
    clock = SettleClock(0.5)
    path = tmp_path / "m.onnx"
    path.write_bytes(b"x")
    stamp = FileStamp.of(path)
    mtime = stamp.mtime_ns / 1e9
    # Written just now: not settled; the same stamp for settle_s of our clock, or an old enough mtime: settled.
    assert clock.left(path, stamp, wall=mtime + 0.1, now=100.0) == pytest.approx(0.4)
    assert clock.left(path, stamp, wall=mtime + 0.2, now=100.5) == 0.0
    assert clock.left(path, stamp, wall=mtime + 0.6, now=100.0) == 0.0
    # A changed stamp starts over; a clock far off (mtime in the future) still settles by our own clock.
    changed = FileStamp(stamp.size + 1, stamp.mtime_ns + 10**9, stamp.inode)
    assert clock.left(path, changed, wall=mtime, now=101.0) == pytest.approx(0.5)
    assert clock.left(path, changed, wall=mtime, now=101.5) == 0.0
    clock.forget_others(set())
    assert clock.left(path, changed, wall=mtime, now=102.0) == pytest.approx(0.5)
