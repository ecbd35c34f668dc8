"""The model repository's layout on disk, read by the service and written by `trainer export --repository`.

Triton's layout, one folder per model and one integer-named folder per version:

    DIR/<name>/<version>/model.onnx     versions are integers >= 1; other sub-folders are ignored
    DIR/<name>/config.json              optional: Triton's model configuration in its JSON form (the service
                                        reads version_policy, dynamic_batching and parameters)

and, beside it or alone, a flat folder of files: `DIR/<name>.onnx` is model <name>, version 1. Names follow the
model-name rule (`service.protocol.keys.check_name`). Entries whose names start with "." are never read: a
version is written into a hidden folder and then renamed into place (`publish_version`), so a reader never sees
half a file under a version's name.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from service.protocol.keys import check_name

MODEL_FILE = "model.onnx"
CONFIG_FILE = "config.json"
FLAT_SUFFIX = ".onnx"
# Hidden folder a version is written into before it is renamed to its number.
INCOMING_PREFIX = ".incoming-"


@dataclass(frozen=True)
class FileStamp:
    """What tells one state of a file from the next: size, modification time and inode (a rename onto the
    same path changes the inode)."""

    size: int
    mtime_ns: int
    inode: int

    @classmethod
    def of(cls, path: Path) -> FileStamp:
        stat = path.stat()
        return cls(stat.st_size, stat.st_mtime_ns, stat.st_ino)


@dataclass(frozen=True)
class VersionFile:
    version: int
    path: Path
    stamp: FileStamp


@dataclass
class ModelFolder:
    """One model as laid out: its versions with a model file, its config file, and why it cannot be served as
    laid out (None when it can)."""

    name: str
    versions: dict[int, VersionFile] = field(default_factory=dict)
    config: Path | None = None
    problem: str | None = None


def version_number(text: str) -> int | None:
    """The version a folder name stands for (a decimal integer >= 1), else None."""
    if not text.isascii() or not text.isdigit():
        return None
    number = int(text)
    return number if number >= 1 else None


def scan_repository(root: Path | str) -> dict[str, ModelFolder]:
    """Every model in `root` with its versions that hold a model file, by name. Raises ValueError when `root`
    is not a readable folder; a file that vanishes while it is being read is skipped (the next scan sees what
    is there then)."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"model repository {root} is not a folder; pass the folder that holds the models")
    models: dict[str, ModelFolder] = {}
    try:
        entries = sorted(os.scandir(root), key=lambda entry: entry.name)
    except OSError as exc:
        raise ValueError(f"model repository {root} cannot be read ({exc.strerror})") from None
    for entry in entries:
        if entry.name.startswith("."):
            continue
        try:
            if entry.is_dir():
                _add(models, entry.name, _scan_model(Path(entry.path)), layout="folder")
            elif entry.is_file() and entry.name.endswith(FLAT_SUFFIX):
                name = entry.name[: -len(FLAT_SUFFIX)]
                path = Path(entry.path)
                found = ModelFolder(name, {1: VersionFile(1, path, FileStamp.of(path))})
                _add(models, name, found, layout="file")
        except FileNotFoundError:
            continue
    return models


def _add(models: dict[str, ModelFolder], name: str, found: ModelFolder, layout: str) -> None:
    try:
        check_name(name)
    except ValueError as exc:
        found = ModelFolder(name, problem=f"{exc}; rename it in the repository")
    if name in models:
        # Both <name>.onnx and <name>/: which one is meant cannot be told, so neither is served.
        found = ModelFolder(
            name,
            problem=f"the repository holds both {name}{FLAT_SUFFIX} and a folder {name}/; keep one of them",
        )
    models[name] = found


def _scan_model(folder: Path) -> ModelFolder:
    model = ModelFolder(folder.name)
    config = folder / CONFIG_FILE
    model.config = config if config.is_file() else None
    for entry in os.scandir(folder):
        version = version_number(entry.name)
        if version is None or not entry.is_dir():
            continue
        path = Path(entry.path) / MODEL_FILE
        try:
            model.versions[version] = VersionFile(version, path, FileStamp.of(path))
        except (FileNotFoundError, NotADirectoryError):
            continue  # a version folder not filled yet
    return model


def next_version(root: Path | str, name: str) -> int:
    """One past the largest version folder of `name` (filled or not), 1 for a new model."""
    folder = Path(root) / check_name(name)
    if not folder.is_dir():
        return 1
    numbers = [version_number(entry.name) for entry in os.scandir(folder) if entry.is_dir()]
    return max((n for n in numbers if n is not None), default=0) + 1


def publish_version(
    root: Path | str, name: str, write: Callable[[Path], object], attempts: int = 100
) -> Path:
    """Write the next version of `name`: `write(path)` fills a file in a hidden folder of the model's, then the
    version folder is claimed (mkdir fails when another writer took that number: the next one is tried) and the
    file renamed into it, so a reader sees the whole file or nothing. Returns the version's model file."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"model repository {root} is not a folder; create it first")
    folder = root / check_name(name)
    folder.mkdir(exist_ok=True)
    incoming = Path(tempfile.mkdtemp(prefix=INCOMING_PREFIX, dir=folder))
    try:
        staged = incoming / MODEL_FILE
        write(staged)
        if not staged.is_file():
            raise ValueError(f"writing {name}'s next version produced no file at {staged}")
        for _ in range(attempts):
            target = folder / str(next_version(root, name))
            try:
                target.mkdir()
            except FileExistsError:
                continue
            os.replace(staged, target / MODEL_FILE)
            return target / MODEL_FILE
        raise ValueError(f"could not claim a version folder for {name} in {attempts} attempts")
    finally:
        shutil.rmtree(incoming, ignore_errors=True)
