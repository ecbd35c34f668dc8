"""`irvs-service`'s flags are generated from ServiceSettings: every setting has a flag whose help gives the
setting's own default and environment twin, an absent flag leaves the setting's default (or its twin) in place,
and a flag beats its twin."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from service.cli import _settings, build_parser
from service.settings import ServiceSettings

ROOT = Path(__file__).resolve().parents[2]


def _help_lines() -> dict[str, str]:
    """Flag -> its help text, from the process's own --help (wide enough that no help wraps)."""
    out = subprocess.run(
        [sys.executable, "-m", "service.cli", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "COLUMNS": "2000"},
    )
    assert out.returncode == 0, out.stderr
    lines: dict[str, str] = {}
    flag = None
    for line in out.stdout.splitlines():
        if match := re.match(r"^  (--[a-z-]+)", line):
            flag = match.group(1)
            lines[flag] = line
        elif flag and line.startswith(" " * 6):  # a flag with a long value name has its help on the next line
            lines[flag] += " " + line.strip()
        else:
            flag = None
    return lines


def _expected_default(name: str, default: object) -> str:
    if isinstance(default, bool):
        positive = "--" + name.removeprefix("no_").replace("_", "-")
        on = default != name.startswith("no_")
        return positive if on else "--no-" + positive.removeprefix("--")
    if default is None or default == []:
        return "none"
    return f"{default:g}" if isinstance(default, float) else str(default)


def test_help_lists_every_setting_with_its_default_and_environment_twin():
    lines = _help_lines()
    assert len(ServiceSettings.model_fields) >= 35
    for name, field in ServiceSettings.model_fields.items():
        flag = "--" + name.removeprefix("no_").replace("_", "-")
        assert flag in lines, f"setting {name} has no flag {flag}"
        line = lines[flag]
        env = f"IRVS_{name.upper()}"
        assert env in line, f"{flag}'s help does not name {env}: {line}"
        assert field.description and field.description.split(";")[0] in line, f"{flag}: {line}"
        if field.is_required():
            assert "[required: this flag or env IRVS_MODEL]" in line
            continue
        shown = _expected_default(name, field.get_default(call_default_factory=True))
        assert f"[default: {shown}; env {env}" in line, (
            f"{flag}'s help does not say its default {shown}: {line}"
        )
    # What had no flag before settings made them.
    assert "[default: 16384; env IRVS_MAX_HEADER_BYTES]" in lines["--max-header-bytes"]
    assert "[default: 1; env IRVS_RETRY_AFTER_S]" in lines["--retry-after-s"]


@pytest.fixture
def no_irvs_env(monkeypatch):
    for key in list(os.environ):
        if key.startswith("IRVS_"):
            monkeypatch.delenv(key)
    return monkeypatch


def test_every_flag_left_out_leaves_the_settings_default(no_irvs_env):
    args = build_parser().parse_args(["--model", "m.onnx"])
    assert vars(args) == {"model": "m.onnx"}
    assert _settings(args) == ServiceSettings(model=Path("m.onnx"))
    for name, field in ServiceSettings.model_fields.items():
        if not field.is_required() and name not in ("name", "model"):
            assert getattr(_settings(args), name) == field.get_default(call_default_factory=True), name


def test_flags_set_their_settings_and_beat_the_environment(no_irvs_env):
    no_irvs_env.setenv("IRVS_MAX_HEADER_BYTES", "4096")
    no_irvs_env.setenv("IRVS_NO_ZENOH", "1")
    no_irvs_env.setenv("IRVS_ZENOH_CONNECT", "tcp/127.0.0.1:7447,tcp/127.0.0.1:7448")
    no_irvs_env.setenv("IRVS_LOG_LEVEL", "DEBUG")
    parser = build_parser()
    env_only = _settings(parser.parse_args(["--model", "m.onnx"]))
    assert env_only.max_header_bytes == 4096 and env_only.no_zenoh and env_only.log_level == "debug"
    assert env_only.zenoh_connect == ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448"]
    flags = _settings(
        parser.parse_args(
            [
                "--model", "m.onnx", "--max-header-bytes", "2048", "--retry-after-s", "3", "--zenoh",
                "--zenoh-connect", "tcp/127.0.0.1:9000", "--zenoh-require-login", "--precision", "fp32",
                "--max-delay-ms", "0.5",
            ]
        )
    )  # fmt: skip
    assert (flags.max_header_bytes, flags.retry_after_s, flags.no_zenoh) == (2048, 3, False)
    assert flags.zenoh_connect == ["tcp/127.0.0.1:9000"] and flags.zenoh_require_login
    assert (flags.precision, flags.max_delay_ms) == ("fp32", 0.5)


def test_a_bad_value_names_its_flag(no_irvs_env):
    parser = build_parser()
    with pytest.raises(Exception, match=r"--max-header-bytes: .*1024"):
        _settings(parser.parse_args(["--model", "m.onnx", "--max-header-bytes", "10"]))
    with pytest.raises(SystemExit):
        parser.parse_args(["--model", "m.onnx", "--precision", "fp16"])
