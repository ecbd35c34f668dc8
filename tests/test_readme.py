"""README.md's shell blocks, read from README.md itself and run in order, as pasted, in one bash session in a fresh
folder.

Tiny settings come from shell functions of the same names wrapped around the real commands: they append options
that shrink the work (argparse takes the last value of an option) and move the README's ports 8000/7447 to free
loopback ports, so the run neither takes minutes per block nor meets another service on this machine. A block
right after an HTML comment `<!-- readme-test: skip (why) -->` is not run (docker, kubectl, torchrun, runs of
an hour); the test lists which were skipped and requires that every other block ran.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
SKIP = re.compile(r"<!--\s*readme-test:\s*skip\b")
# The whole README run: a bound, not a speed assumption (a few minutes on a 2-core machine; far slower when it is
# shared by many jobs).
TIMEOUT_S = 1200

# Settings for the README's training and data commands, small enough for seconds per command.
TINY_CONFIG = {
    "network": {"width": 64, "depth": 2},
    "optim": {"batch_size": 128},
    "ebm": {"train_sampler": {"steps": 10}},
    "inference": {"steps": 20, "num_samples": 16},
    "log_every": 10,
}

SHIMS = r"""
set -euo pipefail
trap 'for p in $(jobs -p); do kill "$p" 2>/dev/null || true; done' EXIT
_ports() {  # the README's ports -> this run's free ports
  MAPPED=()
  local prev="" a
  for a in "$@"; do
    a="${a//:8000/:$README_HTTP_PORT}"
    a="${a//:7447/:$README_ZENOH_PORT}"
    if [ "$prev" = "--port" ] && [ "$a" = "8000" ]; then a="$README_HTTP_PORT"; fi
    MAPPED+=("$a")
    prev="$a"
  done
}
_run() {  # in a background job (`cmd &`) become the command, so `$!` is its pid as without the wrapper
  if [ "$BASHPID" != "$$" ]; then exec "$@"; else command "$@"; fi
}
trainer() {
  case "$1 ${2:-}" in
    "datagen didactic") command trainer "$@" --episodes 50 ;;
    "datagen pointmaze") command trainer "$@" --episodes 3 --ref-episodes 1 ;;
    "datagen kitchen") command trainer "$@" --episodes 1 ;;
    "fit "*) command trainer "$@" --steps 10 --config "$README_TINY_CONFIG" ;;
    "eval "*) command trainer "$@" --episodes 2 ;;
    *) command trainer "$@" ;;
  esac
}
irvs-sim() { _ports "$@"; _run irvs-sim "${MAPPED[@]}" --episodes 1; }
irvs-service() {
  _ports "$@"
  if [ "${1:-}" != "inspect" ] && [[ " $* " != *" --port "* ]]; then MAPPED+=(--port "$README_HTTP_PORT"); fi
  _run irvs-service "${MAPPED[@]}"
}
curl() { _ports "$@"; _run curl "${MAPPED[@]}"; }
"""


def shell_blocks(text: str) -> list[tuple[int, str, str | None]]:
    """(line, code, skip reason or None) of every ```bash block, in order."""
    blocks: list[tuple[int, str, str | None]] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        if lines[i].strip() in ("```bash", "```sh", "```shell"):
            start = i + 1
            end = start
            while lines[end].strip() != "```":
                end += 1
            before = next((lines[j] for j in range(i - 1, -1, -1) if lines[j].strip()), "")
            match = SKIP.search(before)
            reason = before.strip()[match.end() :].strip(" ()->") if match else None
            blocks.append((start, "\n".join(lines[start:end]), reason))
            i = end
        i += 1
    return blocks


def _free_ports(count: int) -> list[int]:
    socks = [socket.socket() for _ in range(count)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def test_the_readme_has_runnable_blocks_and_says_why_it_skips_others():
    blocks = shell_blocks(README.read_text())
    run = [b for b in blocks if b[2] is None]
    skipped = [b for b in blocks if b[2] is not None]
    assert len(run) >= 5, "the README's train / export / serve / clients blocks are gone"
    assert all(reason for _, _, reason in skipped), "every skip marker says why"
    assert any("trainer fit" in code for _, code, _ in run) and any("irvs-sim" in code for _, code, _ in run)


@pytest.mark.timeout(TIMEOUT_S + 60)
def test_readme_blocks_run_as_pasted_in_order(tmp_path):
    blocks = [(line, code) for line, code, reason in shell_blocks(README.read_text()) if reason is None]
    http_port, zenoh_port = _free_ports(2)
    config = tmp_path / "tiny-config.json"
    config.write_text(json.dumps(TINY_CONFIG))
    work = tmp_path / "clone"
    work.mkdir()
    (work / "models").symlink_to(ROOT / "models")  # the committed kitchen model the README serves
    script = [SHIMS]
    for line, code in blocks:
        script += [f'echo "=== README.md block at line {line} (${{SECONDS}} s)" >&2', code]
    script.append('echo "=== README.md: all blocks ran (${SECONDS} s)" >&2')
    (tmp_path / "readme.sh").write_text("\n".join(script) + "\n")
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
        "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p),
        "README_HTTP_PORT": str(http_port),
        "README_ZENOH_PORT": str(zenoh_port),
        "README_TINY_CONFIG": str(config),
        "MINARI_DATASETS_PATH": str(tmp_path / "minari"),
        "MPLBACKEND": "Agg",
        "IRVS_PROGRESS_SECONDS": "60",
    }
    # Its own process group, so a timeout stops the services a block left running too.
    proc = subprocess.Popen(
        ["bash", str(tmp_path / "readme.sh")],
        cwd=work,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        stdout, stderr = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
    markers = re.findall(r"=== README.md block at line (\d+)", stderr)
    last = markers[-1] if markers else "?"
    assert proc.returncode == 0, (
        f"README block at line {last} failed (exit {proc.returncode}):\n{stdout[-3000:]}\n{stderr[-3000:]}"
    )
    assert "=== README.md: all blocks ran" in stderr
    assert len(markers) == len(blocks)
    # What the blocks should have left behind.
    assert (work / "runs/didactic-irvs/summary.json").is_file()
    assert (work / "runs/didactic-irvs/learning-curve.png").is_file()
    assert (work / "didactic.onnx").is_file() and (work / "paths.png").is_file()
    assert '"actions"' in stdout  # the curl /act answer
    # ... for a state of the room, at the README's own settings: in distribution.
    assert '"ood":[false]' in stdout, stdout[-3000:]
