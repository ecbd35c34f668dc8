"""The kserve Python client, installed once per machine into a folder of its own (~/.cache/irvs/kserve-client-KEY)
from the pins in kserve-client.txt, with --no-deps: kserve 0.21.0's own requirements pin protobuf and
python-dateutil below the project's environment and pull its model server's dependencies. Code that uses the
client runs in a subprocess of this interpreter with that folder first on PYTHONPATH, so nothing it shadows
reaches the test process.

    python -m tests.service.kserve_client     # fill the folder (scripts/install does), print its path
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

PINS = Path(__file__).with_name("kserve-client.txt")
# A hang guard, not a speed bar: about 150 MB of wheels on a loaded machine.
INSTALL_TIMEOUT_S = 1800
# pip's words when it cannot reach the package index at all (the one case a test may skip for).
UNREACHABLE = (
    "NewConnectionError",
    "Failed to establish a new connection",
    "Temporary failure in name resolution",
    "Name or service not known",
    "Network is unreachable",
    "ConnectTimeoutError",
    "ProxyError",
)


class IndexUnreachable(RuntimeError):
    """pip could not reach the package index to install the client."""


def folder() -> Path:
    key = hashlib.sha256("\n".join([PINS.read_text(), sys.version]).encode()).hexdigest()[:16]
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "irvs" / f"kserve-client-{key}"


def install() -> Path:
    """The folder holding the pinned client, installed now unless a complete one exists. IndexUnreachable when
    pip cannot reach the package index; RuntimeError for any other failure of pip or of `import kserve`."""
    target = folder()
    if (target / ".complete").is_file():
        return target
    # Installed in a private folder and renamed into place, so concurrent sessions never see half of one.
    partial = target.with_name(f"{target.name}.partial-{os.getpid()}")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    command = [
        sys.executable,
        "-m",
        "pip",
        "install",
        "--quiet",
        "--no-deps",
        "--no-compile",
        "--only-binary=:all:",
        "--retries=5",  # pip's default, named: with none, pip does not print the connection errors read below
    ]
    try:
        done = subprocess.run(
            [*command, "--target", str(partial), "-r", str(PINS)],
            capture_output=True,
            text=True,
            timeout=INSTALL_TIMEOUT_S,
        )
    except subprocess.TimeoutExpired:
        shutil.rmtree(partial, ignore_errors=True)
        raise RuntimeError(f"pip did not install {PINS.name} within {INSTALL_TIMEOUT_S} s") from None
    if done.returncode != 0:
        shutil.rmtree(partial, ignore_errors=True)
        output = done.stdout + done.stderr
        error = IndexUnreachable if any(words in output for words in UNREACHABLE) else RuntimeError
        raise error(f"pip could not install {PINS.name} into {target}: {output[-2000:]}")
    checked = run_with_client(partial, ["-c", "import kserve; print(kserve.__file__)"], timeout=600)
    if checked.returncode != 0 or not checked.stdout.strip().startswith(str(partial)):
        shutil.rmtree(partial, ignore_errors=True)
        raise RuntimeError(
            f"`import kserve` fails from {partial}: {(checked.stdout + checked.stderr)[-2000:]}"
        )
    (partial / ".complete").write_text(PINS.read_text())
    try:
        partial.rename(target)
    except OSError:  # another session finished first (or a stale incomplete folder is in the way)
        if (target / ".complete").is_file():
            shutil.rmtree(partial, ignore_errors=True)
        else:
            shutil.rmtree(target, ignore_errors=True)
            partial.rename(target)
    return target


def run_with_client(target: Path, args: list[str], timeout: float) -> subprocess.CompletedProcess[str]:
    """`python ARGS` of this interpreter with the client's folder first on the module path."""
    paths = [str(target), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}
    return subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, timeout=timeout, env=env, check=False
    )


if __name__ == "__main__":
    print(install())
