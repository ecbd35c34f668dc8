"""The repository's layout on disk (service.protocol.repository): Triton's folders, flat files, name clashes,
unfinished versions, and publishing a version by write-then-rename."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest

from service.protocol.repository import (
    MODEL_FILE,
    FileStamp,
    next_version,
    publish_version,
    scan_repository,
    version_number,
)


def _put(path: Path, data: bytes = b"onnx") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def test_triton_layout_and_flat_files(tmp_path: Path):
    _put(tmp_path / "kitchen" / "1" / MODEL_FILE)
    _put(tmp_path / "kitchen" / "3" / MODEL_FILE)
    (tmp_path / "kitchen" / "4").mkdir()  # not filled yet: not a version
    _put(tmp_path / "kitchen" / "notes" / MODEL_FILE)  # not a number: ignored, as Triton does
    _put(tmp_path / "kitchen" / "0" / MODEL_FILE)  # versions start at 1
    _put(tmp_path / "kitchen" / "config.json", b"{}")
    _put(tmp_path / "maze.onnx")
    _put(tmp_path / "README.txt")
    _put(tmp_path / ".hidden.onnx")
    _put(tmp_path / "kitchen" / ".incoming-x" / MODEL_FILE)
    models = scan_repository(tmp_path)
    assert sorted(models) == ["kitchen", "maze"]
    kitchen = models["kitchen"]
    assert sorted(kitchen.versions) == [1, 3] and kitchen.problem is None
    assert kitchen.config == tmp_path / "kitchen" / "config.json"
    assert kitchen.versions[3].path == tmp_path / "kitchen" / "3" / MODEL_FILE
    maze = models["maze"]
    assert list(maze.versions) == [1] and maze.versions[1].path == tmp_path / "maze.onnx"
    assert maze.config is None


def test_a_name_clash_and_a_bad_name_are_problems(tmp_path: Path):
    _put(tmp_path / "maze.onnx")
    _put(tmp_path / "maze" / "2" / MODEL_FILE)
    _put(tmp_path / "bad name.onnx")
    models = scan_repository(tmp_path)
    assert "both maze.onnx and a folder maze/" in (models["maze"].problem or "")
    assert not models["maze"].versions
    assert "cannot be used in URLs" in (models["bad name"].problem or "")


def test_not_a_folder(tmp_path: Path):
    with pytest.raises(ValueError, match="is not a folder"):
        scan_repository(tmp_path / "missing")


@pytest.mark.parametrize(
    ("text", "number"), [("1", 1), ("12", 12), ("0", None), ("-1", None), ("v1", None), ("١", None)]
)
def test_version_numbers(text: str, number: int | None):
    assert version_number(text) == number


def test_stamp_changes_with_content_and_rename(tmp_path: Path):
    path = _put(tmp_path / "a.onnx", b"one")
    first = FileStamp.of(path)
    other = _put(tmp_path / "b.onnx", b"two")
    os.replace(other, path)
    assert FileStamp.of(path) != first


def test_publish_writes_the_next_version(tmp_path: Path):
    assert next_version(tmp_path, "kitchen") == 1
    first = publish_version(tmp_path, "kitchen", lambda p: p.write_bytes(b"v1"))
    assert first == tmp_path / "kitchen" / "1" / MODEL_FILE and first.read_bytes() == b"v1"
    (tmp_path / "kitchen" / "5").mkdir()  # a claimed but empty folder still counts
    second = publish_version(tmp_path, "kitchen", lambda p: p.write_bytes(b"v6"))
    assert second == tmp_path / "kitchen" / "6" / MODEL_FILE
    assert not [p for p in (tmp_path / "kitchen").iterdir() if p.name.startswith(".")]
    assert sorted(scan_repository(tmp_path)["kitchen"].versions) == [1, 6]


def test_publish_leaves_nothing_when_the_writer_fails(tmp_path: Path):
    def fail(path: Path) -> None:
        path.write_bytes(b"half")
        raise RuntimeError("export failed")

    with pytest.raises(RuntimeError):
        publish_version(tmp_path, "kitchen", fail)
    assert list((tmp_path / "kitchen").iterdir()) == []
    assert scan_repository(tmp_path)["kitchen"].versions == {}


def test_concurrent_publishers_get_distinct_versions(tmp_path: Path):
    paths: list[Path] = []
    lock = threading.Lock()

    def one(i: int) -> None:
        path = publish_version(tmp_path, "kitchen", lambda p: p.write_bytes(str(i).encode()))
        with lock:
            paths.append(path)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    assert sorted(int(p.parent.name) for p in paths) == list(range(1, 9))


def test_publish_checks_the_name_and_the_folder(tmp_path: Path):
    with pytest.raises(ValueError, match="cannot be used in URLs"):
        publish_version(tmp_path, "a/b", lambda p: p.write_bytes(b""))
    with pytest.raises(ValueError, match="is not a folder"):
        publish_version(tmp_path / "missing", "kitchen", lambda p: p.write_bytes(b""))
