"""The process's torch thread count, kept in threads that also run numba's parallel kernels.

numba's OpenMP threading layer and the CPU build of torch share one libgomp: every parallel numba kernel
sets the calling thread's OpenMP thread count to numba's (all cores), and torch's intra-op count in that
thread follows it. A session worker whose fusion ran once would then run perception and stereo on every
core beside the other sessions' workers (measured: ~4x the CPU time per keyframe of the plane-sweep
stereo on 2 cores). ``TorchThreads.restore`` puts back the count the process chose (``--torch-threads``).
"""

from __future__ import annotations

import torch


class TorchThreads:
    """Remembers torch's intra-op thread count when made (in the thread that will use it)."""

    def __init__(self) -> None:
        self.count = torch.get_num_threads()

    def restore(self) -> bool:
        """Set the count back if a numba kernel changed it; True when it had changed."""
        if torch.get_num_threads() == self.count:
            return False
        torch.set_num_threads(self.count)
        return True
