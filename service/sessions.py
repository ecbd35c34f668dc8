"""Warm-started chains: the best final chains of a client session's last request, kept for its next one.

A robot asks for an action at every control step, and consecutive states are close, so the chains that ended
near the last state's modes are a good start for the next state's: its next request starts from the best of them
(lowest tilted energy E - eta_inv * G at the last state) plus fresh uniform chains, and needs fewer Langevin steps
at equal success (`python -m bench.warm`). The chains are kept as they ended, in normalised coordinates. The
action part is the last step's action distribution, which is the service's best guess at the next one: it does
not know the dynamics, so it does not move the chains by the action taken (for actions that are velocities, as in
the four-goal room, the next action is near the last one; where an action is a displacement to a target, the
next one is near zero, and the fresh chains are the ones that find it). G is kept as it is: the return still to
come changes by one step's reward, which the kept chains' Langevin steps absorb.

Memory is bounded: entries are evicted least recently used first when their bytes pass `max_bytes`, and expire
`ttl_s` after their last use. Ids are the client's (one per robot, or per episode); a session's rows are one
block, so its next request warm-starts only with as many rows.
Everything here runs under one lock: the batcher's worker reads and writes it, the metrics read it.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from service.sampler import Segment

# Bytes of bookkeeping counted per entry besides its chains (key, array header, dict slot).
_ENTRY_OVERHEAD = 256


@dataclass(frozen=True)
class SessionConfig:
    # Total bytes of kept chains (all sessions); past it the least recently used sessions are forgotten.
    max_bytes: int = 64 * 1024 * 1024
    # Seconds after its last request past which a session is forgotten.
    ttl_s: float = 60.0
    # Fraction of the chains of a warm request that start from the session's chains (the rest: uniform).
    keep: float = 0.5

    def __post_init__(self) -> None:
        if self.max_bytes < 0 or not self.ttl_s > 0 or not 0.0 < self.keep <= 1.0:
            raise ValueError(
                f"sessions need max_bytes >= 0, ttl_s > 0 and 0 < keep <= 1, got max_bytes={self.max_bytes}, "
                f"ttl_s={self.ttl_s}, keep={self.keep}"
            )

    def kept(self, chains: int) -> int:
        """Chains of a request with `chains` chains that start warm (and that its answer keeps): at least one."""
        return min(chains, max(1, math.floor(self.keep * chains)))


@dataclass
class _Entry:
    # [rows, kept, D] normalised chains, best first.
    chains: np.ndarray
    used: float

    @property
    def nbytes(self) -> int:
        return self.chains.nbytes + _ENTRY_OVERHEAD


class SessionStore:
    """Kept chains per session id, LRU by bytes with a TTL."""

    def __init__(self, config: SessionConfig, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self.clock = clock
        self._entries: OrderedDict[str, _Entry] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        # Lookups that found chains and that did not, sessions forgotten for memory and for age.
        self.hits = 0
        self.misses = 0
        self.evicted = 0
        self.expired = 0

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    @property
    def nbytes(self) -> int:
        return self._bytes

    def warm(self, key: str, rows: int, chains: int, dim: int) -> np.ndarray | None:
        """The start chains kept for `key` ([rows, m, dim], best first, m <= kept(chains)), or None when the id
        is unknown, expired or kept another shape (a batch of other rows: its chains say nothing of these)."""
        now = self.clock()
        with self._lock:
            self._expire(now)
            entry = self._entries.get(key)
            if entry is None or entry.chains.shape[0] != rows or entry.chains.shape[2] != dim:
                self.misses += 1
                return None
            entry.used = now
            self._entries.move_to_end(key)
            self.hits += 1
            return entry.chains[:, : self.config.kept(chains)]

    def put(self, key: str, chains: np.ndarray) -> None:
        """Keep `chains` ([rows, kept, D], best first) for `key`, replacing what it had."""
        now = self.clock()
        entry = _Entry(np.ascontiguousarray(chains, dtype=np.float32), now)
        with self._lock:
            old = self._entries.pop(key, None)
            if old is not None:
                self._bytes -= old.nbytes
            if entry.nbytes > self.config.max_bytes:
                return  # larger than the whole store: kept nowhere
            self._entries[key] = entry
            self._bytes += entry.nbytes
            while self._bytes > self.config.max_bytes:
                _, dropped = self._entries.popitem(last=False)
                self._bytes -= dropped.nbytes
                self.evicted += 1
            self._expire(now)

    def _expire(self, now: float) -> None:
        # Least recently used first: the oldest entries sit at the front.
        while self._entries:
            key, entry = next(iter(self._entries.items()))
            if now - entry.used <= self.config.ttl_s:
                return
            del self._entries[key]
            self._bytes -= entry.nbytes
            self.expired += 1

    def prepare(self, segment: Segment, session: str | None, chains: int, dim: int) -> Segment:
        """`segment` (one request's rows) with its session's kept chains to start from and how many to keep."""
        if session is None:
            return segment
        segment.warm = self.warm(session, segment.rows, chains, dim)
        segment.keep = self.config.kept(chains)
        return segment

    def record(self, session: str | None, kept: np.ndarray | None) -> None:
        """Keep a request's best final chains ([rows, kept, D], `SampleResult.kept`) under its session id."""
        if session is not None and kept is not None:
            self.put(session, kept)
