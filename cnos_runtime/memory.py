"""Keep the process heap from growing with the number of proposals.

glibc raises its mmap threshold each time a large block is freed, so the chunked crops and activations of later
chunks come from the heap, fragment it and are never returned: peak memory then grows with the proposal count
(measured: +250 MB for 500 proposals with chunks of 16). A fixed threshold keeps large blocks in mmap, which
goes back to the system on free.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

M_MMAP_THRESHOLD = -3  # glibc <malloc.h>
MMAP_THRESHOLD_BYTES = 1 << 20


@functools.cache
def fix_mmap_threshold() -> bool:
    """Set glibc's mmap threshold once per process (no-op where libc is not glibc); True when it was set."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))
