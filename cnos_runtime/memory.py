"""Keep the process heap from growing with the number of proposals, and large tensors on huge pages.

glibc raises its mmap threshold each time a large block is freed, so the chunked crops and activations of later
chunks come from the heap, fragment it and are never returned: peak memory then grows with the proposal count
(measured: +250 MB for 500 proposals with chunks of 16). Fixed thresholds stop that: blocks of up to 16 MiB
come from the heap and are reused chunk after chunk, larger ones are mapped and go back to the system on free,
and up to 32 MiB of free heap is kept rather than trimmed. Measured (`benchmarks/runtime.py --only memory`):
peak RSS for 500 vs 50 proposals 1.08x (EfficientNet-Lite0) and 1.07x (ViT-S). A 1 MiB threshold keeps the
peak as flat but maps every activation afresh: its page faults make the descriptors 1.5x (EfficientNet-Lite0)
and 1.2x (ViT-S) slower, most of it system time. At 64 MiB the peak grows 1.12x.

Activations above the mmap threshold (EfficientNet-Lite0's reach 77 MB for a chunk of 16 crops) are still
mapped afresh for each layer, and faulting them in 4 KiB at a time was half the descriptors' CPU, all of it
system time. Backed by 2 MiB transparent huge pages they take 1/512 of the faults (PyTorch's
THP_MEM_ALLOC_ENABLE; the kernel must allow THP, `madvise` or `always` in
/sys/kernel/mm/transparent_hugepage/enabled, else nothing changes).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import mmap
import os

M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3  # glibc <malloc.h>
MMAP_THRESHOLD_BYTES = 16 << 20
TRIM_THRESHOLD_BYTES = 32 << 20
HUGE_PAGES_VARIABLE = "THP_MEM_ALLOC_ENABLE"  # PyTorch reads it once, at its first CPU allocation
PROBE_BYTES = 64 << 20


def mallopt(option: int, value: int) -> bool:
    """glibc's mallopt(option, value); False where libc is not glibc or the value is refused."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        function = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):
        return False
    return bool(function(option, value))


@functools.cache
def fix_mmap_threshold() -> bool:
    """Set glibc's mmap and trim thresholds once per process (no-op where libc is not glibc); True when set."""
    return mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) and mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)


@functools.cache
def huge_page_tensors() -> bool:
    """Ask PyTorch to put CPU tensors of 2 MiB and more on transparent huge pages (it madvises them), unless
    THP_MEM_ALLOC_ENABLE is set already. It must come before the process's first tensor. True when in effect:
    PyTorch then starts such a tensor on a page boundary, where glibc's own mapping puts it 64 bytes past one."""
    os.environ.setdefault(HUGE_PAGES_VARIABLE, "1")
    try:
        import torch
    except ImportError:  # an environment without PyTorch (the add-on's Blender 4.2 check): nothing to tune
        return False
    probe = torch.empty(PROBE_BYTES, dtype=torch.uint8)  # above any mmap threshold: mapped, never touched
    return probe.data_ptr() % mmap.PAGESIZE == 0


def tune_memory() -> None:
    """What the `cnos` command (and each of its Ray workers) sets first: glibc's thresholds, huge-page tensors."""
    fix_mmap_threshold()
    huge_page_tensors()
