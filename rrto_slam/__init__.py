"""rrto-slam: COLMAP-free camera tracking and 3D Gaussian Splatting with reliability-regulated trajectory
optimisation and a GTSAM fixed-lag backend."""

import os as _os

__version__ = "0.1.0"

# OpenMP threads (Numba's kernels and PyTorch both use libgomp) sleep rather than spin between parallel regions.
# Spinning threads of two processes on shared cores starve each other: under load, one render of 20,000
# Gaussians at 160x120 took 305 ms with spinning threads and 27 ms with passive ones. libgomp reads this when it
# is loaded, so it is set before torch is imported.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


TORCH_THREADS = int(_os.environ.get("RRTO_SLAM_TORCH_THREADS", "1"))


def _limit_torch_threads() -> None:
    """One PyTorch intra-op thread unless ``RRTO_SLAM_TORCH_THREADS`` says otherwise.

    The tensors here are small (tens of thousands of Gaussians), and the per-pixel work runs in the Numba
    kernels' own threads. With two intra-op threads on two busy cores, projecting 20,000 Gaussians took 248 ms
    instead of 5.5 ms (tools/bench_render.py reports the thread count it ran with).
    """
    import torch

    torch.set_num_threads(TORCH_THREADS)


def restore_torch_threads() -> None:
    """Called after every parallel Numba kernel. Numba's OpenMP threading layer and PyTorch share libgomp, and each
    kernel launch sets the OpenMP thread count, which PyTorch reads as its own: without this, PyTorch ran two
    intra-op threads beside Numba's after the first render, whatever :func:`_limit_torch_threads` had set."""
    import torch

    if torch.get_num_threads() != TORCH_THREADS:
        torch.set_num_threads(TORCH_THREADS)


_limit_torch_threads()
