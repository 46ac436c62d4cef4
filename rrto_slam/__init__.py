"""rrto-slam: COLMAP-free camera tracking and 3D Gaussian Splatting with reliability-regulated trajectory
optimisation and a GTSAM fixed-lag backend."""

import os as _os

__version__ = "0.1.0"

# OpenMP threads (Numba's kernels and PyTorch both use libgomp) sleep rather than spin between parallel regions:
# spinning threads of two processes on shared cores starve each other. libgomp reads this when it is loaded, so it
# is set before torch is imported.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# OpenCV's and FFmpeg's own log lines ("[ WARN:0@...]", "moov atom not found") would stand beside the one-line
# error rrto-slam prints for the same problem; OpenCV reads these when it is loaded.
_os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
_os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")


def _writable(folder: str) -> bool:
    """Whether a file can be created in ``folder`` (created if missing)."""
    import tempfile

    try:
        _os.makedirs(folder, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False


def numba_cache_dir(package_dir: str, home: str, writable=_writable) -> str | None:
    """Where Numba should cache the compiled kernels when neither of its own places works, else None.

    Numba caches beside the sources (``__pycache__``) or under ``~/.cache/numba``; where neither is writable (an
    installed package run by another user without a writable HOME) it refuses to import the kernels at all. Then
    the cache goes to a per-user folder of the temporary directory.
    """
    import tempfile

    if writable(_os.path.join(package_dir, "__pycache__")) or writable(_os.path.join(home, ".cache", "numba")):
        return None
    uid = _os.getuid() if hasattr(_os, "getuid") else "user"
    return _os.path.join(tempfile.gettempdir(), f"rrto-slam-numba-{uid}")


if "NUMBA_CACHE_DIR" not in _os.environ:
    _fallback = numba_cache_dir(_os.path.join(_os.path.dirname(__file__), "render"), _os.path.expanduser("~"))
    if _fallback is not None:
        _os.environ["NUMBA_CACHE_DIR"] = _fallback


TORCH_THREADS = int(_os.environ.get("RRTO_SLAM_TORCH_THREADS", "1"))


def _limit_torch_threads() -> None:
    """One PyTorch intra-op thread unless ``RRTO_SLAM_TORCH_THREADS`` says otherwise.

    The tensors here are small (tens of thousands of Gaussians), and the per-pixel work runs in the Numba
    kernels' own threads: a second intra-op thread only competes with them for the cores (tools/bench_render.py
    reports the thread count it ran with).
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


_API = ("track", "resume", "make_config", "open_input")  # the library API (rrto_slam/api.py), imported on first use


def __getattr__(name: str):
    if name in _API:
        from rrto_slam import api

        return getattr(api, name)
    raise AttributeError(f"module 'rrto_slam' has no attribute {name!r}")


__all__ = ["__version__", *_API]
