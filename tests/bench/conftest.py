import pytest
import torch


@pytest.fixture
def one_thread():
    """One torch thread, as the benchmarks run (tiny models are slower with more on a busy machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
