"""Export a run folder to the formats other tools read: TUM, COLMAP (text), nerfstudio, 3DGS PLY."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np

from rrto_slam.camera import Intrinsics
from rrto_slam.errors import InputError
from rrto_slam.file_interface import (
    ColmapImage,
    ColmapModel,
    colmap_camera_from_intrinsics,
    read_gaussian_ply,
    read_tum_trajectory,
    write_colmap_text,
    write_nerfstudio,
)

log = logging.getLogger(__name__)
FORMATS = ("tum", "colmap", "nerfstudio", "ply")


def _load_run(run: Path) -> tuple[dict, np.ndarray, np.ndarray]:
    if not (run / "run.json").is_file():
        raise InputError(f"{run}: not a run folder (no run.json)")
    meta = json.loads((run / "run.json").read_text())
    if not (run / "trajectory.txt").is_file():
        raise InputError(f"{run}: the run has no trajectory.txt")
    ts, poses = read_tum_trajectory(run / "trajectory.txt")
    return meta, ts, poses


def _image_names(n: int) -> list[str]:
    return [f"frame_{i:06d}.png" for i in range(n)]


def _write_images(meta: dict, out_images: Path, n: int) -> bool:
    """Re-read the run's source at its tracking resolution and write the tracked frames as PNG."""
    from rrto_slam.data import open_source

    src_meta = meta["source"]
    try:
        w, h = src_meta["resolution"]
        src = open_source(src_meta["path"], stride=src_meta["stride"], max_frames=src_meta["max_frames"],
                          resolution=(w, h), **src_meta.get("options", {}))
    except InputError as exc:
        log.warning("images not exported: the run's source is not readable here (%s)", exc)
        return False
    out_images.mkdir(parents=True, exist_ok=True)
    for k, name in enumerate(_image_names(min(n, len(src)))):
        rgb = (src[k].rgb * 255 + 0.5).astype(np.uint8)
        cv2.imwrite(str(out_images / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return True


def export_run(run: str | Path, fmt: str, out: str | Path, images: bool = True) -> Path:
    """Write ``run`` as ``fmt`` to ``out`` (a file for tum/ply, a folder for colmap/nerfstudio)."""
    run, out = Path(run), Path(out)
    if fmt not in FORMATS:
        raise InputError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    meta, ts, poses_c2w = _load_run(run)
    intr_vals = meta["source"]["intrinsics"]
    w, h = meta["source"]["resolution"]
    intr = Intrinsics(*intr_vals, w, h)
    if fmt == "tum":
        shutil.copyfile(run / "trajectory.txt", out)
    elif fmt == "ply":
        if not (run / "gaussians.ply").is_file():
            raise InputError(f"{run}: the run has no gaussians.ply")
        shutil.copyfile(run / "gaussians.ply", out)
    elif fmt == "colmap":
        names = _image_names(len(ts))
        imgs = [ColmapImage(k + 1, names[k], 1, np.linalg.inv(poses_c2w[k])) for k in range(len(ts))]
        model = ColmapModel({1: colmap_camera_from_intrinsics(1, intr)}, imgs)
        if (run / "gaussians.ply").is_file():
            cloud = read_gaussian_ply(run / "gaussians.ply")
            model.points_xyz = cloud.means.numpy().astype(np.float64)
            model.points_rgb = (cloud.colors.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
        write_colmap_text(out / "sparse" / "0", model)
        if images:
            _write_images(meta, out / "images", len(ts))
    else:  # nerfstudio
        names = [f"images/{n}" for n in _image_names(len(ts))]
        out.mkdir(parents=True, exist_ok=True)
        write_nerfstudio(out / "transforms.json", intr, names, poses_c2w)
        if images:
            _write_images(meta, out / "images", len(ts))
    return out
