"""Keep freed memory inside the process (glibc's malloc).

By default glibc serves big blocks from fresh mmap'ed pages and hands the top of the heap back to the system,
so a training step, which allocates and frees hundreds of activation tensors of about 0.5 MB, faults its pages
back in on every step: on the cpu preset that costs more CPU than the element-wise arithmetic around it. Fixed
thresholds keep the freed blocks for reuse. Only allocation changes: every result stays the same.
"""

from __future__ import annotations

import ctypes
import logging

log = logging.getLogger(__name__)

# mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# Blocks up to 32 MiB (glibc's largest mmap threshold) come from the heap, and up to 512 MiB of freed heap is kept.
MMAP_THRESHOLD = 32 << 20
TRIM_THRESHOLD = 512 << 20


def keep_freed_memory() -> bool:
    """Set the thresholds; False (and nothing changed) where the C library is not glibc."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    done = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )
    if not done:
        log.debug("mallopt refused the thresholds; freed memory goes back to the system as before")
    return done
