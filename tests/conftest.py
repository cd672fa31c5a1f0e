import os

import pytest
import torch

# Tests run on the CPU; 2 threads match the CI machine and keep timings of parallel runs sane.
torch.set_num_threads(int(os.environ.get("DEFORMNET_TEST_THREADS", "2")))


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield
