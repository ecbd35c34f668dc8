import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def single_torch_thread():
    # The test networks are tiny: one thread avoids oversubscribing a small, busy CPU (several times faster).
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
