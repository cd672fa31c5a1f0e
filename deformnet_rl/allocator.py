"""Keep freed memory in the process, so that large temporaries are not page-faulted in anew each step.

PyTorch's CPU tensors come straight from ``malloc``. glibc serves every block above its mmap threshold (at
most 32 MiB) with a fresh ``mmap`` and unmaps it on ``free``, so each large temporary of a training step is
faulted in page by page and zeroed by the kernel every time: a paper-sized NeRF step (65,536 samples x 256
channels = 64 MiB per activation) took 287,000 minor page faults, and 30 % of its time. With
``mallopt(M_MMAP_MAX, 0)`` the blocks come from the heap, and ``M_TRIM_THRESHOLD`` keeps the freed heap
mapped, so the next step reuses the same pages (870 faults; the step 1.43x faster, measured side by side
in fresh processes by ``benchmarks/nerf.py``). The price: the process keeps its peak heap instead of
returning it to the system, and the heap can fragment (PyTorch's 64-byte-aligned blocks do not always fit
a freed hole of their own size), so the peak is higher: 790 against 526 MiB for that step. The gain holds
for a loop's steady state, where many blocks of a few sizes are freed and coalesce, not for one block
allocated and freed alone.

Written by hand because it is one ``mallopt`` call: jemalloc or tcmalloc (``LD_PRELOAD``, or
``python -m torch.backends.xeon.run_cpu --enable-jemalloc``) do the same, but must be installed and set
before the process starts. ``deformnet-rl`` calls :func:`retain_freed_memory` first thing; call it at the
start of your own training loop on Linux.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import platform

__all__ = ["retain_freed_memory"]

# glibc's <malloc.h>
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
_GLIBC_MMAP_MAX, _GLIBC_TRIM_THRESHOLD = 65536, 128 * 1024  # glibc's defaults


def _libc():
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") else None


def retain_freed_memory(enabled: bool = True) -> bool:
    """Serve large blocks from the heap and keep freed heap memory (``enabled``), or restore glibc's defaults.

    Returns:
        True where it was applied (Linux with glibc); False elsewhere, where it does not apply (macOS and
        musl have other allocators) and nothing was changed.
    """
    libc = _libc()
    if libc is None:
        return False
    if enabled:
        ok = libc.mallopt(_M_MMAP_MAX, 0) and libc.mallopt(_M_TRIM_THRESHOLD, 2**31 - 1)
    else:
        ok = libc.mallopt(_M_MMAP_MAX, _GLIBC_MMAP_MAX) and libc.mallopt(_M_TRIM_THRESHOLD, _GLIBC_TRIM_THRESHOLD)
        libc.malloc_trim(0)
    return bool(ok)
