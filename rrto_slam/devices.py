"""Where a run's tensors live (``--device``).

Images, depth maps, Gaussians and renders live on the run's device. Poses, their tangent steps and the solvers'
small systems (6-vectors, 6 x 6 normal equations) stay on the host in float64: they are the boundary with GTSAM and
numpy, a few dozen numbers each, and :func:`rrto_slam.render.render` takes a host pose to the cloud's device
(differentiably). Host copies of images (OpenCV's features, the monocular depth's matching) and of the outputs go
through :func:`to_host`, so the places a device tensor leaves the device are the ones that name it.
"""

from __future__ import annotations

import numpy as np
import torch

from rrto_slam.errors import InputError

HOST = torch.device("cpu")


def identity_pose() -> torch.Tensor:
    """The (4, 4) float64 identity on the host: a pose, or a transition, with no motion."""
    return torch.eye(4, dtype=torch.float64, device=HOST)


def to_host(t: torch.Tensor) -> np.ndarray:
    """``t`` as a numpy array (a copy where it lives on a device, the same memory on the host)."""
    return t.detach().cpu().numpy()


def is_host(t: torch.Tensor) -> bool:
    return t.device.type == "cpu"


def check_device(name: str, what: str = "--device") -> None:
    """Refuse a device this machine does not have, before anything is tracked."""
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise InputError(f"{what} {name}: no CUDA device is available")
        index = torch.device(name).index
        if index is not None and index >= torch.cuda.device_count():
            raise InputError(f"{what} {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
