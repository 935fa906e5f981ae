"""A session worker keeps the process's torch thread count although numba's parallel kernels move it."""

import threading

import numba
import numpy as np
import torch
from embodiedsplat_server.threads import TorchThreads


@numba.njit(parallel=True, cache=False)
def _parallel_sum(a):
    s = 0.0
    for i in numba.prange(a.shape[0]):
        s += a[i]
    return s


def test_torch_threads_restored_after_a_parallel_numba_kernel():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    seen = {}

    def worker():
        kept = TorchThreads()
        seen["start"] = torch.get_num_threads()
        _parallel_sum(np.ones(10_000))
        seen["after_kernel"] = torch.get_num_threads()
        if seen["after_kernel"] == 1:   # numba's pool did not move it here (another layer, or set earlier)
            torch.set_num_threads(2)    # the same move, made by hand
        seen["changed"] = kept.restore()
        seen["restored"] = torch.get_num_threads()
        seen["again"] = kept.restore()

    try:
        t = threading.Thread(target=worker)
        t.start()
        t.join()
    finally:
        torch.set_num_threads(before)
    assert seen["start"] == 1
    assert seen["changed"] is True and seen["restored"] == 1 and seen["again"] is False
