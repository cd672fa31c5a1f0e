import platform
import resource

import pytest
import torch

from deformnet_rl.allocator import retain_freed_memory

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the setting is glibc's mallopt")

_MIB = 64  # above glibc's largest mmap threshold (32 MiB): always a fresh mmap under its defaults


def _faults_of_a_fresh_block() -> int:
    """Minor page faults of allocating, touching and freeing a 64 MiB tensor, after such blocks were freed."""
    for _ in range(2):  # allocated, touched, freed (the heap grows to fit on the first rounds)
        torch.ones(_MIB * 2**20 // 4)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    torch.ones(_MIB * 2**20 // 4)
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


def test_retained_heap_serves_a_freed_large_block_again_without_page_faults():
    pages = _MIB * 2**20 // resource.getpagesize()
    try:
        assert retain_freed_memory(False)
        assert _faults_of_a_fresh_block() > 0.8 * pages  # glibc's default: a new mmap, every page faulted in
        assert retain_freed_memory(True)
        assert _faults_of_a_fresh_block() < 0.1 * pages  # the freed heap block is reused
    finally:
        retain_freed_memory(True)  # what deformnet-rl runs with
