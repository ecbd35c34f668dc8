"""The model repository at run time (service.repository.manager) on real tiny models: loading at start, hot
reload by polling, load and unload calls in each model-control mode, version policies, bad files, limits, and
requests accepted by a version that is then retired."""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from service.errors import NotFound, ServiceError
from service.protocol.repository import MODEL_FILE, publish_version
from service.protocol.sampler import SamplerSettings
from service.repository.manager import LoadRefused, ModelRepository, RepositorySettings
from service.repository.policy import VersionPolicy
from service.repository.states import ModelState
from service.settings import ServiceSettings

LIMIT_S = 120.0


def _until(check: Callable[[], bool], what: str) -> None:
    end = time.monotonic() + LIMIT_S
    while not check():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _states(repo: ModelRepository, name: str) -> dict[int, str]:
    return {row.version: str(row.state) for row in repo.index() if row.name == name}


def _copy(model: Path) -> Callable[[Path], None]:
    return lambda path: shutil.copyfile(model, path)


@pytest.fixture
def settings(tiny_models: dict[str, Path]) -> ServiceSettings:
    return ServiceSettings(model=tiny_models["irvs"], threads=1, no_zenoh=True, drain_timeout_s=30)


@pytest.fixture
def make(settings: ServiceSettings) -> Iterator[Callable[..., ModelRepository]]:
    made: list[ModelRepository] = []

    def build(root: Path | None = None, **options) -> ModelRepository:
        options.setdefault("poll_s", 0.05)
        options.setdefault("settle_s", 0.05)
        repo = ModelRepository(RepositorySettings(root=root, **options), settings)
        made.append(repo)
        repo.start()
        return repo

    yield build
    for repo in made:
        repo.stop()


def _act(repo: ModelRepository, name: str | None = None, version: int | None = None):
    obs = np.zeros((1, 2), dtype=np.float32)
    runtime, job = repo.submit(name, version, lambda rt: rt.submit(obs, SamplerSettings()))
    return runtime, job.future.result(LIMIT_S)


def test_poll_swaps_to_a_new_version_and_retires_the_old(tmp_path: Path, tiny_models, make):
    publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    repo = make(tmp_path, mode="poll")
    assert _states(repo, "room") == {1: "READY"}
    runtime, _ = _act(repo)
    assert runtime.version == 1
    publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    _until(lambda: repo.runtime("room").version == 2, "version 2 to serve")
    _until(lambda: _states(repo, "room") == {1: "UNAVAILABLE", 2: "READY"}, "version 1 to unload")
    (row,) = [r for r in repo.index() if r.version == 1]
    assert row.reason.startswith("retired: version 2 serves now") or "version policy" in row.reason
    assert _act(repo, "room")[0].version == 2
    with pytest.raises(NotFound, match="version 1 of model 'room' is not ready"):
        _act(repo, "room", 1)


def test_removing_the_newest_version_goes_back_to_the_one_before(tmp_path: Path, tiny_models, make):
    publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    repo = make(tmp_path, mode="poll")
    newest = publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    _until(lambda: repo.runtime("room").version == 2, "version 2 to serve")
    shutil.rmtree(newest.parent)
    _until(lambda: repo.runtime("room").version == 1, "version 1 to serve again")
    _until(lambda: _states(repo, "room") == {1: "READY"}, "version 2 to be forgotten")


def test_a_file_still_being_written_is_left_alone(tmp_path: Path, tiny_models, make):
    publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    repo = make(tmp_path, mode="poll", settle_s=0.5)
    data = tiny_models["irvs"].read_bytes()
    target = tmp_path / "room" / "2" / MODEL_FILE
    target.parent.mkdir()
    # A slow copy straight into place: a chunk every 0.1 s, never a pause as long as the settle time.
    chunks = [data[i : i + len(data) // 10 + 1] for i in range(0, len(data), len(data) // 10 + 1)]
    seen: set[str] = set()
    with target.open("wb") as out:
        for chunk in chunks:
            out.write(chunk)
            out.flush()
            seen |= {row.reason for row in repo.index() if row.version == 2}
            time.sleep(0.1)
    assert seen <= {"", "the file is still changing"}, seen  # never tried half-written
    _until(lambda: repo.runtime("room").version == 2, "the finished file to serve")


def test_sessions_never_cross_a_version(tmp_path: Path, tiny_models, make):
    publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    repo = make(tmp_path, mode="explicit", load_at_start=("*",))
    obs = np.zeros((1, 2), dtype=np.float32)

    def warm_rows() -> int | None:
        settings = SamplerSettings(session="robot-1")
        _, job = repo.submit("room", None, lambda rt: rt.submit(obs, settings))
        return job.future.result(LIMIT_S).warm_rows

    assert warm_rows() == 0 and warm_rows() == 1  # the second request starts from the first's chains
    publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    repo.load("room")
    assert warm_rows() == 0  # version 2 has never seen this session


def test_a_bad_file_is_unavailable_and_the_rest_keep_serving(tmp_path: Path, tiny_models, make):
    publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    shutil.copyfile(tiny_models["bc"], tmp_path / "bc.onnx")
    repo = make(tmp_path, mode="poll")
    bad = publish_version(tmp_path, "room", lambda path: path.write_bytes(b"not an onnx file"))

    def failed() -> str:
        rows = [r for r in repo.index() if r.name == "room" and r.version == 2]
        return rows[0].reason if rows and rows[0].state is ModelState.UNAVAILABLE else ""

    _until(lambda: "ONNX" in failed(), "version 2 to fail")
    assert failed() == f"{bad} is not an ONNX model file"
    assert _states(repo, "room")[1] == "READY" and _act(repo, "room")[0].version == 1
    assert _act(repo, "bc")[0].name == "bc"
    # Not tried again while the file is as it was; a good file in its place is.
    time.sleep(0.3)
    assert _states(repo, "room")[2] == "UNAVAILABLE"
    shutil.copyfile(tiny_models["irvs"], tmp_path / "room" / "2" / "incoming")
    (tmp_path / "room" / "2" / "incoming").replace(tmp_path / "room" / "2" / MODEL_FILE)
    _until(lambda: repo.runtime("room").version == 2, "the repaired version 2 to serve")


def test_requests_accepted_by_a_retired_version_are_answered(tmp_path: Path, tiny_models, make):
    publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    repo = make(tmp_path, mode="explicit", load_at_start=("room",))
    old = repo.runtime("room")
    obs = np.zeros((1, 2), dtype=np.float32)
    # Queue work on version 1, then swap: every job of version 1 is still answered by version 1.
    jobs = [
        repo.submit("room", None, lambda rt: rt.submit(obs, SamplerSettings(steps=200)))[1].future
        for _ in range(20)
    ]
    publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    repo.load("room")
    assert repo.runtime("room").version == 2 and old.version == 1
    for job in jobs:
        assert job.result(LIMIT_S).result.actions.shape == (1, 2)
    _until(lambda: _states(repo, "room") == {1: "UNAVAILABLE", 2: "READY"}, "version 1 to unload")
    assert repo.dropped == 0


def test_modes_none_and_explicit(tmp_path: Path, tiny_models, make):
    publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    shutil.copyfile(tiny_models["bc"], tmp_path / "bc.onnx")
    fixed = make(tmp_path, mode="none")
    assert fixed.serving() == ["bc", "room"]
    with pytest.raises(LoadRefused, match="not allowed in model-control mode none"):
        fixed.unload("room")
    publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    time.sleep(0.3)
    assert fixed.runtime("room").version == 1  # mode none never looks again

    explicit = make(tmp_path, mode="explicit")
    assert explicit.serving() == [] and explicit.readiness() == (
        False,
        "no model is ready",
    )
    with pytest.raises(NotFound, match="no model is ready"):
        _act(explicit)
    rows = explicit.load("room")
    assert {r.version: str(r.state) for r in rows} == {2: "READY", 1: "UNAVAILABLE"}
    assert explicit.serving() == ["room"] and explicit.readiness() == (True, "ready")
    with pytest.raises(LoadRefused, match="not in the repository"):
        explicit.load("maze")


def test_unload_holds_until_a_load_call_in_poll_mode(tmp_path: Path, tiny_models, make):
    publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    repo = make(tmp_path, mode="poll")
    repo.unload("room")
    with pytest.raises(NotFound, match="no version ready"):
        _act(repo, "room")
    _until(lambda: _states(repo, "room") == {1: "UNAVAILABLE"}, "the unload")
    publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    time.sleep(0.4)  # several looks at the folder: an unloaded model stays unloaded
    assert repo.serving() == []
    assert {r.reason for r in repo.index()} == {"unloaded"}
    repo.load("room")
    assert repo.runtime("room").version == 2


def test_version_policies_per_service_and_per_model(tmp_path: Path, tiny_models, make):
    for _ in range(3):
        publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
        publish_version(tmp_path, "other", _copy(tiny_models["bc"]))
    (tmp_path / "other" / "config.json").write_text('{"version_policy": {"specific": {"versions": [1, 3]}}}')
    repo = make(tmp_path, policy=VersionPolicy("latest", 2))
    assert _states(repo, "room") == {1: "UNAVAILABLE", 2: "READY", 3: "READY"}
    assert _states(repo, "other") == {1: "READY", 2: "UNAVAILABLE", 3: "READY"}
    assert _act(repo, "room")[0].version == 3 and _act(repo, "room", 2)[0].version == 2
    (row,) = [r for r in repo.index() if r.name == "other" and r.version == 2]
    assert row.reason == "not chosen by the version policy (specific:1,3)"


def test_a_load_call_config_and_a_bad_config(tmp_path: Path, tiny_models, make):
    for _ in range(2):
        publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    repo = make(tmp_path, mode="explicit")
    repo.load(
        "room",
        config='{"version_policy": {"all": {}}, "dynamic_batching": {"default_queue_policy": {"max_queue_size": 3}}}',
    )
    assert _states(repo, "room") == {1: "READY", 2: "READY"}
    assert repo.runtime("room").batcher.queue_limit == 3
    with pytest.raises(LoadRefused, match="unknown configuration keys"):
        repo.load("room", config='{"versions": 1}')
    (tmp_path / "room" / "config.json").write_text("{")
    with pytest.raises(LoadRefused, match="config.json is not valid JSON"):
        repo.load("room")


def test_several_models_need_a_name_and_limits_refuse(tmp_path: Path, tiny_models, make):
    shutil.copyfile(tiny_models["irvs"], tmp_path / "a.onnx")
    shutil.copyfile(tiny_models["bc"], tmp_path / "b.onnx")
    repo = make(tmp_path, max_models=1)
    assert repo.serving() == ["a"]
    (row,) = [r for r in repo.index() if r.name == "b"]
    assert row.state is ModelState.UNAVAILABLE and row.reason.startswith(
        "--max-models 1: 1 models are loaded (a)"
    )
    both = make(tmp_path)
    with pytest.raises(ServiceError, match=r"several models \(a, b\); name one with 'model'") as info:
        _act(both)
    assert info.value.status == 422
    with pytest.raises(NotFound, match="model 'c' is not served here; this service serves 'a', 'b'"):
        _act(both, "c")
    small = make(tmp_path, max_model_mb=1e-6)
    assert small.serving() == [] and "--max-model-mb" in small.index()[0].reason


def test_files_as_a_repository_and_a_layout_problem(tmp_path: Path, tiny_models, make):
    one = make(None, files={"kitchen": tiny_models["irvs"]})
    runtime, _ = _act(one)
    assert (runtime.name, runtime.version) == ("kitchen", 1)
    shutil.copyfile(tiny_models["bc"], tmp_path / "m.onnx")
    publish_version(tmp_path, "m", _copy(tiny_models["bc"]))
    clash = make(tmp_path)
    (row,) = clash.index()
    assert row.version is None and "both m.onnx and a folder m/" in row.reason
