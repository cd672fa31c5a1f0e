import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the setting is glibc's mallopt")

# A training loop in small: an MLP's forward and backward on 65,536 x 256 activations (64 MiB each, above
# glibc's largest mmap threshold); prints the minor page faults of each of 8 steps. Run in a fresh process
# so that no earlier test's allocator state counts.
_PROBE = """
import resource, sys, torch
from deformnet_rl.allocator import retain_freed_memory
if sys.argv[1] == "heap":
    assert retain_freed_memory(True)
torch.manual_seed(0)
mlp = torch.nn.Sequential(*[m for _ in range(3) for m in (torch.nn.Linear(256, 256), torch.nn.ReLU())])
x = torch.randn(65536, 256)
for _ in range(8):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    mlp.zero_grad(set_to_none=True)
    mlp(x).square().mean().backward()
    print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults_per_step(allocator: str) -> list[int]:
    out = subprocess.run([sys.executable, "-c", _PROBE, allocator], capture_output=True, text=True, check=True)
    return [int(line) for line in out.stdout.split()]


def test_retained_heap_serves_a_training_steps_temporaries_without_page_faults():
    pages_per_activation = 65536 * 256 * 4 // 4096
    default, heap = _faults_per_step("malloc"), _faults_per_step("heap")
    # glibc's defaults: every 64 MiB temporary is a fresh mmap, faulted in anew on every step
    assert min(default[2:]) > 4 * pages_per_activation
    # retained heap: the steps reuse it. The heap still grows by a block or a few on some of the first steps,
    # and on a loaded machine later too (fragmentation, see the allocator's docs; measured: 0-65,536 faults a
    # step, against 262,000 under the defaults), so the check is on the total and on fault-free steps, not on
    # every step.
    assert sum(heap[2:]) < 0.25 * sum(default[2:])
    assert min(heap[2:]) < 0.05 * pages_per_activation
