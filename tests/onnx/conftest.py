import pytest
import torch


@pytest.fixture
def torch_generic_kernels():
    """PyTorch on two threads: then its CPU bilinear runs the generic kernel for images too
    (on one thread, 3-channel images take a channels-last kernel that sums the four corners in
    another order, a float rounding apart), the kernel whose sums ``zole.zoom`` reproduces."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(threads)
