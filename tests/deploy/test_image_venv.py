"""The irvs-service image, checked without a container engine: the build stage of the Dockerfile is replayed
(its COPY sources and its RUN commands, read from the file and run by sh as the image's build runs them, with
PIP_NO_INDEX=1 as scripts/image builds it) into a fresh virtual environment; torch must not be
importable there; the image's ENTRYPOINT, ENV and WORKDIR then serve a real exported model, joined to a Zenoh
router opened from deploy/zenoh/router.json5, until /readyz answers and an action comes back over HTTP and Zenoh.

Wheels come from a wheelhouse of exactly the pinned files (plus the build backend), filled once per machine by
`pip download` (served from pip's cache when it has them) and kept under ~/.cache/irvs; the install itself runs
with --no-index and no pip configuration, so the test needs no network once the wheelhouse exists.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import sysconfig
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
import zenoh

from tests.deploy.dockerfile import DOCKERFILE, ROOT, stages
from tests.loopback import loopback_client

# The first test also builds the session's image venv (two pip installs): minutes on a loaded machine.
pytestmark = [pytest.mark.slow, pytest.mark.timeout(2400)]

PINS = ROOT / "deploy" / "requirements-service.txt"
ROUTER_CONFIG = ROOT / "deploy" / "zenoh" / "router.json5"
IMAGE_VENV = "/opt/venv"
# Hang guards, not speed bars (a bare service start took over two minutes at load 20 on 2 cores).
LIMIT_S = 300.0


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _wheelhouse() -> Path:
    """A folder holding every pinned wheel and the build backend, downloaded once per machine."""
    build_requires = tomllib.loads((ROOT / "pyproject.toml").read_text())["build-system"]["requires"]
    key = hashlib.sha256(
        "\n".join([PINS.read_text(), *build_requires, sysconfig.get_platform(), sys.version]).encode()
    ).hexdigest()[:16]
    if os.environ.get("IRVS_WHEELHOUSE"):
        return Path(os.environ["IRVS_WHEELHOUSE"])  # prepared by hand: used as it is, never filled or removed
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    folder = cache / "irvs" / f"wheelhouse-{key}"
    if (folder / ".complete").is_file():
        return folder
    # Filled in a private folder and renamed into place, so concurrent test sessions never see half of one.
    partial = folder.with_name(f"{folder.name}.partial-{os.getpid()}")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    command = [sys.executable, "-m", "pip", "download", "--quiet", "--only-binary=:all:", "--no-deps"]
    fetched = subprocess.run(
        [*command, "--dest", str(partial), "-r", str(PINS), *build_requires],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if fetched.returncode != 0:
        shutil.rmtree(partial, ignore_errors=True)
        raise AssertionError(
            f"could not fill the wheelhouse {folder} (needs the package index once, or a folder of the pinned "
            f"wheels and the build backend in $IRVS_WHEELHOUSE): {fetched.stderr[-2000:]}"
        )
    (partial / ".complete").write_text("\n".join(build_requires) + "\n")
    try:
        partial.rename(folder)
    except OSError:  # another session finished first (or a stale incomplete folder is in the way)
        if not (folder / ".complete").is_file():
            shutil.rmtree(folder, ignore_errors=True)
            partial.rename(folder)
        else:
            shutil.rmtree(partial, ignore_errors=True)
    return folder


@dataclass
class ImageVenv:
    venv: Path
    log: list[str]

    @property
    def bin(self) -> Path:
        return self.venv / "bin"


def _stage_copy(sources: list[str], target: Path) -> None:
    """COPY SRC... DEST of the build context (the repository) into `target`."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")  # as .dockerignore says
    for source in sources:
        path = ROOT / source
        if path.is_dir():
            shutil.copytree(path, target, ignore=ignore, dirs_exist_ok=True)
        else:
            target.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, target / path.name)


def _replay_build_stage(root: Path, wheelhouse: Path) -> list[str]:
    """Run the build stage's instructions here, as scripts/image builds it (PIP_NO_INDEX=1, build arguments at
    their defaults), with its absolute paths moved under `root`: /opt/venv, WORKDIR /src, and the COPY
    destinations (the context's wheelhouse joined by the pinned wheels). Each RUN runs in sh, as in the image,
    with the venv's bin first on PATH. Returns the RUN commands as run."""
    build = stages()[0]
    venv = root / "venv"
    moved = {IMAGE_VENV: str(venv), "/src": str(root / "src"), "/wheels": str(root / "wheels")}

    def move(text: str) -> str:
        for old, new in moved.items():
            text = re.sub(rf"(?<![\w/.-]){re.escape(old)}(?=/|\s|$|\")", new, text)
        return text

    env = {k: v for k, v in os.environ.items() if not k.startswith(("PIP_", "VIRTUAL_ENV", "PYTHONPATH"))}
    env["PIP_CONFIG_FILE"] = os.devnull  # the image's pip has no site configuration either
    env["PIP_NO_INDEX"] = "1"  # scripts/image's --build-arg: nothing from the network
    # The base image's `python`: this interpreter (a venv made from a venv is made from its base).
    shims = root / "bin"
    shims.mkdir()
    (shims / "python").symlink_to(sys.executable)
    env["PATH"] = f"{shims}:/usr/bin:/bin"
    log: list[str] = []
    workdir = root
    for instruction in build.instructions:
        if instruction.keyword == "WORKDIR":
            workdir = Path(move(instruction.args))
            workdir.mkdir(parents=True, exist_ok=True)
        elif instruction.keyword == "COPY":
            assert not instruction.args.startswith("--"), instruction.args
            *sources, dest = instruction.args.split()
            target = Path(move(dest)) if dest.startswith("/") else workdir / dest
            _stage_copy(sources, target)
            if dest.rstrip("/") == "/wheels":
                for wheel in wheelhouse.glob("*.whl"):
                    shutil.copy2(wheel, target / wheel.name)
        elif instruction.keyword == "ARG":
            name, _, default = instruction.args.partition("=")
            if default:
                env[name] = default
        elif instruction.keyword == "RUN":
            command = move(instruction.args)
            done = subprocess.run(
                ["sh", "-c", command], cwd=workdir, env=env, capture_output=True, text=True, timeout=900
            )
            assert done.returncode == 0, f"RUN {command} failed:\n{done.stdout[-2000:]}{done.stderr[-3000:]}"
            log.append(instruction.args)
        elif instruction.keyword == "ENV":
            for pair in shlex.split(instruction.args):
                key, _, value = pair.partition("=")
                env[key] = move(value).replace("$PATH", env["PATH"])
        else:
            raise AssertionError(f"the replay does not know {instruction.keyword} in the build stage")
    return log


@pytest.fixture(scope="session")
def image_venv(tmp_path_factory: pytest.TempPathFactory) -> ImageVenv:
    """The image's /opt/venv, built here once per test session."""
    root = tmp_path_factory.mktemp("image")
    log = _replay_build_stage(root, _wheelhouse())
    return ImageVenv(venv=root / "venv", log=log)


def test_replay_ran_the_dockerfile_installs(image_venv: ImageVenv) -> None:
    installs = [line for line in image_venv.log if "pip install" in line]
    assert [line.split("&&")[0].strip() for line in installs[:2]] == [
        "pip install --no-cache-dir --find-links /wheels -r deploy/requirements-service.txt",
        'pip install --no-cache-dir --find-links /wheels "./[service]"',
    ], f"the Dockerfile's installs changed; check this test still mirrors them: {installs}"
    assert "pip check" in installs[1]
    # The last step is the GPU swap, a no-op at the default IRVS_DEVICE=cpu: onnxruntime stays.
    assert image_venv.log[-1].startswith('if [ "$IRVS_DEVICE" = gpu ]')
    assert list((image_venv.venv / "lib").glob("python3*/site-packages/onnxruntime/__init__.py"))


def test_every_console_script_left_in_the_image_runs(image_venv: ImageVenv) -> None:
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    left = [name for name in scripts if (image_venv.bin / name).exists()]
    assert left == ["irvs-service"], f"scripts the image cannot run must be removed in the Dockerfile: {left}"
    done = subprocess.run([str(image_venv.bin / "irvs-service"), "--help"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


@pytest.mark.parametrize("module", ["torch", "mujoco", "gymnasium", "trainer", "clients"])
def test_heavy_and_foreign_packages_are_absent(image_venv: ImageVenv, module: str) -> None:
    probe = f"import importlib.util, sys; sys.exit(importlib.util.find_spec({module!r}) is not None)"
    # The image sets no PYTHONPATH; a developer's (pointing at a checkout) must not leak into the probe.
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    done = subprocess.run([str(image_venv.bin / "python"), "-c", probe], cwd=image_venv.venv, env=env)
    assert done.returncode == 0, f"{module} is importable in the service image"


@pytest.fixture
def router() -> Iterator[str]:
    """A Zenoh router from the compose/k8s config, listening on a loopback port instead of every interface."""
    config = zenoh.Config.from_file(str(ROUTER_CONFIG))
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    with zenoh.open(config):
        yield endpoint


def test_entrypoint_serves_a_real_model_until_ready(
    image_venv: ImageVenv, tiny_models: dict[str, Path], router: str, tmp_path: Path
) -> None:
    final = stages()[-1]
    (workdir,) = final.all("WORKDIR")
    (entrypoint,) = final.all("ENTRYPOINT")
    (health,) = final.all("HEALTHCHECK")
    # The mounted models folder, as `docker run -v "$PWD/models:/models"` gives it.
    models = tmp_path / workdir.args.strip("/")
    models.mkdir()
    shutil.copy(tiny_models["irvs"], models / "kitchen.onnx")

    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("IRVS_", "PIP_"))}
    env.update(final.env())
    assert (
        env["IRVS_HOST"] == "0.0.0.0"
    )  # what the image says; here the loopback stands in for the pod network
    env.update(
        IRVS_HOST="127.0.0.1",
        IRVS_PORT=str(port),
        IRVS_ZENOH_LISTEN=env["IRVS_ZENOH_LISTEN"].replace("0.0.0.0", "127.0.0.1").rsplit(":", 1)[0]
        + f":{_free_port()}",
        IRVS_ZENOH_CONNECT=router,  # as compose and k8s connect it
        PATH=env["PATH"].replace(f"{IMAGE_VENV}/bin", str(image_venv.bin)),
        IRVS_THREADS="1",
    )
    command = [*entrypoint.exec_form(), "--model", "kitchen.onnx"]
    assert shutil.which(command[0], path=env["PATH"]) == str(image_venv.bin / "irvs-service")
    server = subprocess.Popen(
        command, cwd=models, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    base = f"http://127.0.0.1:{port}"
    client = loopback_client(base_url=base, timeout=LIMIT_S)
    try:
        deadline = time.monotonic() + LIMIT_S
        ready = None
        while time.monotonic() < deadline and server.poll() is None:
            try:
                ready = client.get("/readyz", timeout=2)
                if ready.status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        assert ready is not None and ready.status_code == 200, (
            f"/readyz never answered 200: {_output(server)}"
        )

        # The image's HEALTHCHECK command, run by the image's python, passes.
        check = subprocess.run(health.exec_form(), env=env, capture_output=True, text=True, timeout=LIMIT_S)
        assert check.returncode == 0, check.stderr

        card = client.get("/v1/model").json()
        obs_dim = card["card"]["obs_dim"] if "card" in card else card["obs_dim"]
        request = {"observations": [[0.0] * obs_dim], "seed": 1}
        act = client.post("/act", json=request)
        assert act.status_code == 200, act.text
        assert act.json()["model"] == "kitchen"

        # A client that knows only the router's endpoint gets the same answer over Zenoh.
        from service.protocol.zenoh_config import zenoh_config

        with zenoh.open(zenoh_config(connect=[router], listen=["tcp/127.0.0.1:0"])) as session:
            answer = None
            deadline = time.monotonic() + LIMIT_S
            while answer is None and time.monotonic() < deadline:
                for reply in session.get("irvs/kitchen/act", payload=json.dumps(request), timeout=LIMIT_S):
                    if reply.ok:
                        answer = json.loads(reply.ok.payload.to_bytes())
                if answer is None:
                    time.sleep(0.2)
        assert answer is not None, "no Zenoh reply through the router"
        assert answer["actions"] == act.json()["actions"]

        server.send_signal(signal.SIGTERM)
        assert server.wait(timeout=LIMIT_S) == 0, _output(server)
    finally:
        client.close()
        if server.poll() is None:
            server.kill()
            server.wait()


def _output(server: subprocess.Popen[str]) -> str:
    if server.poll() is None:
        server.kill()
    out, _ = server.communicate(timeout=LIMIT_S)
    return out[-3000:]


def test_dockerfile_is_what_was_replayed() -> None:
    # A guard for the replay above: it reads the same file the image is built from.
    assert DOCKERFILE.name == "Dockerfile" and stages()[0].name == "build"
