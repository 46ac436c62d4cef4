"""The device plumbing (``--device``), tested where there is no GPU (:mod:`rrto_slam.devices`).

A run places every tensor on purpose: images, depth, Gaussians and renders on the run's device, poses and the
solvers' small systems on the host. With PyTorch's default device set to ``meta`` (which holds no data), a tensor
created without saying where lands there, and the first operation that mixes it with a real one fails: a run that
completes under it places no tensor by default. The ``torch`` reference backend without the compiled kernels is the
path a CUDA device without gsplat takes, and every solver code path a GPU run takes but gsplat's rasteriser.
"""

from __future__ import annotations

import sys
from collections import Counter

import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode

from rrto_slam.config import load_config
from rrto_slam.data import open_source
from rrto_slam.errors import InputError
from rrto_slam.pipeline import Tracker, depth_mode, track_sequence
from rrto_slam.render import resolve_backend

# the render backend and kernels of a run: the CPU's own, and what a CUDA device without gsplat runs
CPU_KERNELS = ["backend=cpu"]
REFERENCE = ["backend=torch", "compiled_kernels=false"]
SMALL = ["overlap_stages=false", "mapping.replay_iters=5", "local.max_iters=10"]


@pytest.fixture
def meta_default():
    torch.set_default_device("meta")
    try:
        yield
    finally:
        torch.set_default_device(None)


def _cfg(overrides: list[str]):
    # the default device is per thread, so overlap_stages' second thread would not see it: one thread here
    return load_config("default", [*overrides, *SMALL])


@pytest.mark.parametrize("path, depth", [(CPU_KERNELS, "sensor"), (REFERENCE, "sensor"), (CPU_KERNELS, "geometric")],
                         ids=["cpu kernels", "torch reference", "monocular"])
def test_a_run_places_every_tensor_on_purpose(synth_smooth, path, depth, meta_default):
    src = open_source(synth_smooth, max_frames=3, resolution=(40, 30))
    placed = track_sequence(src, _cfg([*path, f"depth={depth}"]), progress=False)
    torch.set_default_device(None)
    plain = track_sequence(src, _cfg([*path, f"depth={depth}"]), progress=False)
    assert np.array_equal(placed.poses_c2w, plain.poses_c2w)
    assert placed.confidences[1] is not None and placed.summary["gaussians"] > 0


class HostCopies(TorchFunctionMode):
    """Counts, per function of the package, the tensors of more than ``floor`` elements copied to the host
    (``.cpu()``, ``.numpy()``, ``.tolist()``): a device's synchronisation and transfer, where they are not no-ops.
    Calls through :func:`rrto_slam.devices.to_host` count at its caller."""

    def __init__(self, floor: int = 64):
        super().__init__()
        self.floor, self.sites, self._copied = floor, Counter(), None

    def __torch_function__(self, func, types, args=(), kwargs=None):
        t, name = args[0] if args else None, getattr(func, "__name__", "")
        out = func(*args, **(kwargs or {}))
        if name == "numpy" and t is self._copied:  # ``.cpu().numpy()``: one copy
            return out
        self._copied = out if name == "cpu" else None
        if name in ("cpu", "numpy", "tolist") and isinstance(t, torch.Tensor) and t.numel() > self.floor:
            f = sys._getframe(1)
            while f is not None and ("rrto_slam" not in f.f_code.co_filename
                                     or f.f_code.co_filename.endswith("devices.py")):
                f = f.f_back
            if f is not None:
                self.sites[f"{f.f_code.co_filename.rsplit('rrto_slam', 1)[1][1:]}:{f.f_code.co_name}"] += 1
        return out


def test_the_solvers_copy_nothing_to_the_host(synth_smooth):
    """On the path a device takes, images leave it once per frame at most (the features' OpenCV, the local
    model's hole filling); no solver iteration copies one. The one exception is the ``torch`` reference's tile
    binning, on the host per render: gsplat bins on the device."""
    src = open_source(synth_smooth, max_frames=4, resolution=(40, 30))
    cfg = _cfg(REFERENCE)
    tracker = Tracker(src.intrinsics, cfg, n_frames=len(src), depth=depth_mode(src, cfg))
    with HostCopies() as copies:
        for i in range(len(src)):
            tracker.step(src[i], i)
    binning = copies.sites.pop("render/__init__.py:render")
    assert binning > 100 * len(src)  # the probe is live: every render of every solve bins on the host
    assert copies.sites and max(copies.sites.values()) <= 3 * len(src), copies.sites


def test_auto_picks_a_backend_the_device_can_run(monkeypatch):
    import rrto_slam.render as render_module

    cuda = torch.device("cuda")
    monkeypatch.setattr(render_module, "gsplat_available", lambda: False)
    assert resolve_backend("auto", torch.device("cpu")) == "cpu"
    assert resolve_backend("auto", cuda) == "torch"
    monkeypatch.setattr(render_module, "gsplat_available", lambda: True)
    assert resolve_backend("auto", cuda) == "gsplat"
    with pytest.raises(ValueError, match="CPU tensors"):
        resolve_backend("cpu", cuda)


def test_a_device_is_checked_before_anything_runs(synth_smooth, tmp_path):
    with pytest.raises(InputError, match="'cpu' renders CPU tensors only"):
        load_config("default", ["device=cuda", "backend=cpu"])
    with pytest.raises(InputError, match="not one of cpu, cuda"):
        load_config("default", ["device=gpu"])
    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device: the refusal below cannot happen here")
    with pytest.raises(InputError, match="no CUDA device is available"):
        track_sequence(open_source(synth_smooth, max_frames=2), load_config("default", ["device=cuda"]),
                       tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


def test_a_solve_on_gsplat_keeps_its_compositing_order_on_the_reference(synth_smooth, monkeypatch):
    """gsplat sorts by the camera depth of each render's own pose and takes no other order, and the tracker's solves
    need theirs frozen (without it this pair's solve ends over ten times further off): on a gsplat run the
    linearisations and trial steps render with the ``torch`` reference in the frozen order, the rest with gsplat.
    Here the ``cpu`` backend stands in for gsplat's rasteriser, which needs a GPU."""
    import rrto_slam.tracking.pose as pose
    from rrto_slam.tracking import build_local_model, track_pose

    src = open_source(synth_smooth, max_frames=2)
    f0, f1 = src[0], src[1]
    cfg = load_config("default", ["tracking.depth_edge=0"])  # every depth pixel compared, order matters most there
    local = build_local_model(torch.from_numpy(f0.rgb), torch.from_numpy(f0.depth), src.intrinsics, cfg.local)
    calls, rasterise = [], pose.render

    def on_gsplat(cloud, camera, world_to_camera, *, backend="auto", sort_depths=None, **kw):
        calls.append((backend, sort_depths is not None))
        if backend == "gsplat":
            assert sort_depths is None, "gsplat takes no compositing order"
            backend = "cpu"
        return rasterise(cloud, camera, world_to_camera, backend=backend, sort_depths=sort_depths, **kw)

    monkeypatch.setattr(pose, "resolve_backend", lambda backend, device: backend)
    monkeypatch.setattr(pose, "render", on_gsplat)
    res = track_pose(local.cloud, src.intrinsics, torch.from_numpy(f1.rgb), torch.from_numpy(f1.depth),
                     torch.eye(4, dtype=torch.float64), cfg.tracking, "gsplat", local.median_depth)
    assert ("torch", True) in calls and ("gsplat", False) in calls  # the solve's renders, the start's scoring
    assert set(calls) == {("torch", True), ("gsplat", False)}
    reference = np.linalg.inv(f1.pose_c2w) @ f0.pose_c2w
    frozen = np.abs(res.delta.numpy() - reference)[:3, 3].max()
    # the same solve with each render in its own pose's order, as gsplat would composite them
    monkeypatch.setattr(pose, "render", lambda cloud, camera, w2c, *, backend="auto", sort_depths=None, **kw:
                        rasterise(cloud, camera, w2c, backend="cpu", **kw))
    monkeypatch.setattr(pose, "resolve_backend", lambda backend, device: "torch")
    unordered = track_pose(local.cloud, src.intrinsics, torch.from_numpy(f1.rgb), torch.from_numpy(f1.depth),
                           torch.eye(4, dtype=torch.float64), cfg.tracking, "gsplat", local.median_depth).delta
    assert frozen < 0.003 and np.abs(unordered.numpy() - reference)[:3, 3].max() > 10 * frozen
