"""When a file in the repository has stopped changing, so a version is never loaded while it is being written.

A file counts as settled when its last modification is at least `settle_s` old, or when the poller has seen
the same stamp (size, mtime, inode) for `settle_s` of its own clock (for file systems whose clocks differ from
ours). A copy still in progress keeps changing its stamp and is left alone; a writer that stalls longer than
`settle_s` may have half a file tried, which fails the contract check, and the version is tried again once
the file changes. `trainer export --repository` never leaves such a file (write, then rename).
"""

from __future__ import annotations

import time
from pathlib import Path

from service.protocol.repository import FileStamp


class SettleClock:
    def __init__(self, settle_s: float) -> None:
        if settle_s < 0:
            raise ValueError(f"settle_s must be >= 0, got {settle_s}")
        self.settle_s = settle_s
        # path -> (stamp, time.monotonic() when this stamp was first seen)
        self._seen: dict[Path, tuple[FileStamp, float]] = {}

    def left(
        self, path: Path, stamp: FileStamp, *, wall: float | None = None, now: float | None = None
    ) -> float:
        """Seconds until the file at `path`, now at `stamp`, counts as settled (0: it does)."""
        wall = time.time() if wall is None else wall
        now = time.monotonic() if now is None else now
        seen = self._seen.get(path)
        if seen is None or seen[0] != stamp:
            self._seen[path] = seen = (stamp, now)
        age = wall - stamp.mtime_ns / 1e9
        return max(min(self.settle_s - age, self.settle_s - (now - seen[1])), 0.0)

    def forget_others(self, paths: set[Path]) -> None:
        """Drop what is known of files no longer in the repository."""
        for path in list(self._seen):
            if path not in paths:
                del self._seen[path]
