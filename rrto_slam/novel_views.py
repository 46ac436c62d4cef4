"""Novel-view evaluation on held-out frames (docs/design.md section 6; CF-3DGS's protocol).

With ``eval_views``, every 8th frame of the tracked sequence (positions 4, 12, 20, ...) is left out of tracking.
After the run, each held-out pose starts at the geodesic midpoint of its tracked neighbours, is optimised
photometrically against the frozen global model (no depth: the view is scored on colour), and the render is
scored with PSNR, SSIM (11x11 Gaussian window, sigma 1.5) and LPIPS where the ``lpips`` package and its weights are
present locally (nothing is downloaded; otherwise ``null`` with the reason).
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import torch

from rrto_slam.camera import Intrinsics
from rrto_slam.config import Config
from rrto_slam.devices import to_host
from rrto_slam.errors import DiskFullError, InputError
from rrto_slam.file_interface import atomic_write
from rrto_slam.geometry import invert, se3_exp, se3_log
from rrto_slam.images import rgb_to_u8
from rrto_slam.losses import psnr, ssim
from rrto_slam.render import GaussianCloud, render
from rrto_slam.tracking import track_pose

Tensor = torch.Tensor
HOLDOUT_EVERY, HOLDOUT_OFFSET = 8, 4
log = logging.getLogger(__name__)


def is_held_out(position: int) -> bool:
    """Whether the frame at this position of the tracked sequence is held out (4, 12, 20, ...)."""
    return position % HOLDOUT_EVERY == HOLDOUT_OFFSET


def interpolate_pose(a: Tensor, b: Tensor, t: float = 0.5) -> Tensor:
    """Pose at fraction ``t`` along the SE(3) geodesic from ``a`` to ``b`` (world-to-camera, float64)."""
    return se3_exp(t * se3_log(b @ invert(a))) @ a


def lpips_scorer():
    """An LPIPS function if the ``lpips`` package and its (locally cached) weights load, else ``(None, reason)``."""
    try:
        import lpips  # noqa: F401
    except ImportError:
        return None, "the lpips package is not installed (pip install lpips; weights must already be cached)"
    # LPIPS(alex) builds torchvision's AlexNet, whose ImageNet weights come from torch hub: never fetch them here
    cached = Path(torch.hub.get_dir()) / "checkpoints" / "alexnet-owt-7be5be79.pth"
    if not cached.is_file():
        return None, f"the AlexNet weights LPIPS needs are not in the local torch hub cache ({cached})"
    try:
        import lpips

        net = lpips.LPIPS(net="alex", verbose=False, pretrained=True)
    except Exception as exc:  # noqa: BLE001 - any failure to load weights locally means no LPIPS
        return None, f"LPIPS weights could not be loaded locally ({type(exc).__name__})"

    def score(a: Tensor, b: Tensor) -> float:
        with torch.no_grad():
            x = a.permute(2, 0, 1)[None].float() * 2 - 1
            y = b.permute(2, 0, 1)[None].float() * 2 - 1
            return float(net(x, y))

    return score, None


def evaluate_views(cloud: GaussianCloud, camera: Intrinsics, held: list[tuple[int, object]],
                   tracked: dict[int, Tensor], cfg: Config, out_dir: Path | None, median_depth: float = 1.0) -> dict:
    """Score the held-out frames against the frozen ``cloud``.

    Args:
        held: ``(position, frame)`` of each held-out frame.
        tracked: world-to-camera pose of each tracked position.
    """
    positions = sorted(tracked)
    lp, lp_reason = lpips_scorer()
    views = []
    folder = out_dir / "novel_views" if out_dir is not None else None
    if folder is not None:
        if folder.is_symlink():  # the tool makes this folder itself: a link planted there is not followed
            raise InputError(f"{folder} is a symbolic link; rrto-slam creates that folder itself: remove the link")
        folder.mkdir(parents=True, exist_ok=True)
    for pos, frame in held:
        before = [p for p in positions if p < pos]
        after = [p for p in positions if p > pos]
        if before and after:
            a, b = before[-1], after[0]
            init = interpolate_pose(tracked[a], tracked[b], (pos - a) / (b - a))
        else:
            init = tracked[before[-1] if before else after[0]]
        rgb = torch.from_numpy(frame.rgb)
        res = track_pose(cloud, camera, rgb, None, init, cfg.tracking, cfg.backend, median_depth,
                         compiled=cfg.compiled_kernels)
        with torch.no_grad():
            out = render(cloud, camera, res.delta.to(rgb.dtype), backend=cfg.backend,
                         compiled=cfg.compiled_kernels).rgb.clamp(0, 1)
        view = {"position": pos, "index": frame.index, "psnr": psnr(out, rgb),
                "ssim": float(ssim(out, rgb, cfg.compiled_kernels)),
                "lpips": lp(out, rgb) if lp is not None else None}
        views.append(view)
        if folder is not None:
            for name, img in (("render", out), ("gt", rgb)):
                bgr = cv2.cvtColor(rgb_to_u8(to_host(img)), cv2.COLOR_RGB2BGR)
                path = folder / f"{frame.index:06d}.{name}.png"
                try:  # encoded here and written as every file is: no link planted in the folder is followed
                    _, png = cv2.imencode(".png", bgr)
                    with atomic_write(path, "wb") as f:
                        f.write(png.tobytes())
                except (OSError, DiskFullError):
                    log.warning("%s: could not write the image; the view's scores are in run.json", path)
    summary = {"views": views, "psnr": _mean(v["psnr"] for v in views), "ssim": _mean(v["ssim"] for v in views),
               "lpips": _mean(v["lpips"] for v in views) if lp is not None else None}
    if lp is None:
        summary["lpips_reason"] = lp_reason
    return summary


def _mean(values) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None
