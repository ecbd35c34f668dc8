"""One CPU budget for every loaded model version: their sampler calls take the cores in turn, first asked first
served. Each version's engine already runs a call on all `--threads` cores; two calls at once would make both
threads pools fight over the same cores (ONNX Runtime's workers spin while they wait), so calls of different
versions queue here instead, and a call never waits behind more than one call of each other version."""

from __future__ import annotations

import threading
from collections import deque
from types import TracebackType


class Turns:
    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._waiting: deque[object] = deque()
        self._held = False

    def __enter__(self) -> Turns:
        me = object()
        with self._cond:
            self._waiting.append(me)
            while self._held or self._waiting[0] is not me:
                self._cond.wait()
            self._waiting.popleft()
            self._held = True
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        with self._cond:
            self._held = False
            self._cond.notify_all()
