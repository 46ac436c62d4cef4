"""Export a run folder to the formats other tools read: TUM, COLMAP (text), nerfstudio, 3DGS PLY."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np

from rrto_slam.camera import Intrinsics
from rrto_slam.errors import InputError
from rrto_slam.file_interface import (
    ColmapCamera,
    ColmapImage,
    ColmapModel,
    read_gaussian_ply,
    write_colmap_model,
    write_nerfstudio,
    write_rgb_image,
)
from rrto_slam.run_folder import GAUSSIANS, TRAJECTORY, RunFolder

log = logging.getLogger(__name__)
FORMATS = ("tum", "colmap", "nerfstudio", "ply")


def _image_names(n: int) -> list[str]:
    return [f"frame_{i:06d}.png" for i in range(n)]


def _write_images(folder: RunFolder, out_images: Path, names: list[str]) -> bool:
    """Re-read the run's source at its tracking resolution and write each tracked frame (held-out views skipped)
    under the name its pose is exported with."""
    try:
        src = folder.reopen_source()
    except InputError as exc:
        log.warning("images not exported: the run's source is not readable here (%s)", exc)
        return False
    position = {src.source_index(k): k for k in range(len(src))}
    indices = folder.tracked_indices()[: len(names)]
    out_images.mkdir(parents=True, exist_ok=True)
    for index, name in zip(indices, names):
        write_rgb_image(out_images / name, src[position[index]].rgb)
    return True


def export_run(run: str | Path, fmt: str, out: str | Path, images: bool = True) -> Path:
    """Write ``run`` as ``fmt`` to ``out`` (a file for tum/ply, a folder for colmap/nerfstudio)."""
    run, out = Path(run), Path(out)
    if fmt not in FORMATS:
        raise InputError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    _check_target(out, fmt)
    folder = RunFolder(run)
    meta = folder.meta()
    ts, poses_c2w = folder.trajectory()
    intr_vals = meta["source"]["intrinsics"]
    w, h = meta["source"]["resolution"]
    intr = Intrinsics(*intr_vals, w, h)
    if fmt == "tum":
        shutil.copyfile(folder.file(TRAJECTORY), out)
    elif fmt == "ply":
        if not folder.file(GAUSSIANS).is_file():
            raise InputError(f"{run}: the run has no {GAUSSIANS}")
        shutil.copyfile(folder.file(GAUSSIANS), out)
    elif fmt == "colmap":
        names = _image_names(len(ts))
        imgs = [ColmapImage(k + 1, names[k], 1, np.linalg.inv(poses_c2w[k])) for k in range(len(ts))]
        model = ColmapModel({1: ColmapCamera.pinhole(1, intr)}, imgs)
        if folder.file(GAUSSIANS).is_file():
            cloud = read_gaussian_ply(folder.file(GAUSSIANS))
            model.points_xyz = cloud.means.numpy().astype(np.float64)
            model.points_rgb = (cloud.colors.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
        write_colmap_model(out / "sparse" / "0", model)
        if images:
            _write_images(folder, out / "images", names)
    else:  # nerfstudio
        names = [f"images/{n}" for n in _image_names(len(ts))]
        out.mkdir(parents=True, exist_ok=True)
        write_nerfstudio(out / "transforms.json", intr, names, poses_c2w)
        if images:
            _write_images(folder, out / "images", _image_names(len(ts)))
    return out


def _check_target(out: Path, fmt: str) -> None:
    """tum / ply write a new file; colmap / nerfstudio a new or empty folder. Nothing there is replaced."""
    if fmt in ("tum", "ply"):
        if out.is_dir():
            raise InputError(f"{out}: --out for a {fmt} export is a file to create; this is a folder")
        if out.exists():
            raise InputError(f"{out}: already exists; export writes a new file (remove it or choose another name)")
        if not out.parent.is_dir():
            raise InputError(f"{out.parent}: no such folder")
    elif out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"{out}: already exists and is not an empty folder; a {fmt} export writes a new folder")
