import os

import pytest
import torch

# Tests run on the CPU. The CI machine has 2 cores: one process gets 2 torch threads; under pytest-xdist
# (`make test` runs PYTEST_WORKERS processes) each worker gets its share, so the workers do not oversubscribe.
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
torch.set_num_threads(int(os.environ.get("DEFORMNET_TEST_THREADS", str(max(1, 2 // _WORKERS)))))


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield
