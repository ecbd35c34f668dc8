"""The run folder's files and the rules for starting or resuming a run in one (torch-free: the command line
checks them before anything loads)."""

from __future__ import annotations

from pathlib import Path

CONFIG_FILE = "config.json"
DATASET_FILE = "dataset.json"
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_FILE = "checkpoint.pt"

# What `trainer fit` writes into a run folder; --force removes these (and nothing else) before a fresh run.
RUN_FILES = (
    CONFIG_FILE,
    DATASET_FILE,
    METRICS_FILE,
    CHECKPOINT_FILE,
    "checkpoint.tmp",
    "summary.json",
    "learning-curve.png",
    "eval.json",
)


def check_resumable(run_dir: Path) -> None:
    """FileNotFoundError in one sentence unless `run_dir` holds a checkpoint to resume from."""
    path = run_dir / CHECKPOINT_FILE
    if path.is_file():
        return
    if (run_dir / CONFIG_FILE).is_file():
        raise FileNotFoundError(
            f"--resume: {path} does not exist (the run stopped before its first checkpoint); start it afresh "
            "with --force instead"
        )
    raise FileNotFoundError(f"--resume: {path} does not exist; start the run without --resume")


def check_run_folder(out: Path, *, resume: bool, force: bool) -> None:
    """Refuse to start a fresh run over an earlier one unless --force (which removes its run files), and to
    resume a run that has no checkpoint."""
    if resume:
        check_resumable(out)
        return
    if not out.exists():
        return
    if not out.is_dir():
        raise NotADirectoryError(f"--out {out} exists and is not a folder")
    if not any(out.iterdir()):
        return
    if not force:
        if not (out / CHECKPOINT_FILE).is_file() and (out / CONFIG_FILE).is_file():
            # Stopped before its first checkpoint: nothing to resume (--resume says the same).
            raise FileExistsError(
                f"--out {out} holds a run that stopped before its first checkpoint; pass --force to start it "
                "afresh, or choose a new --out"
            )
        raise FileExistsError(
            f"--out {out} already holds files; pass --resume to continue its run, --force to start afresh there, "
            "or choose a new --out"
        )
    for name in RUN_FILES:
        (out / name).unlink(missing_ok=True)
