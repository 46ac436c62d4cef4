"""Export a run folder to the formats other tools read: TUM, COLMAP (text), nerfstudio, 3DGS PLY."""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from rrto_slam.camera import Intrinsics
from rrto_slam.errors import InputError
from rrto_slam.file_interface import (
    ColmapCamera,
    ColmapImage,
    ColmapModel,
    atomic_write,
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


def _image_frames(folder: RunFolder, n_poses: int):
    """The run's source and the source position of each pose's frame, or None (with a warning) where the source
    cannot be read here; frames.csv is checked against the trajectory and the source first."""
    folder.tracked_indices()  # frames.csv as the run wrote it, whether or not the source can be read
    try:
        src = folder.reopen_source()
    except InputError as exc:
        log.warning("images not exported: the run's source is not readable here (%s)", exc)
        return None
    position = {src.source_index(k): k for k in range(len(src))}
    return src, [position[i] for i in folder.checked_indices(src, n_poses)]


def _write_images(frames, out_images: Path, names: list[str]) -> None:
    """Each tracked frame at the run's tracking resolution (held-out views skipped), under the name its pose is
    exported with."""
    src, positions = frames
    out_images.mkdir()
    for pos, name in zip(positions, names):
        write_rgb_image(out_images / name, src[pos].rgb)


def export_run(run: str | Path, fmt: str, out: str | Path, images: bool = True) -> Path:
    """Write ``run`` as ``fmt`` to ``out`` (a file for tum/ply, a folder for colmap/nerfstudio). Everything is read
    and checked first and written into a temporary file or folder beside ``out``, renamed into place when complete:
    a run folder that cannot be exported leaves nothing behind."""
    run, out = Path(run), Path(out)
    if fmt not in FORMATS:
        raise InputError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    _check_target(out, fmt)
    folder = RunFolder(run)
    meta = folder.meta()
    ts, poses_c2w = folder.trajectory()
    w, h = meta["source"]["resolution"]
    intr = Intrinsics(*meta["source"]["intrinsics"], w, h)
    if fmt in ("tum", "ply"):
        name = TRAJECTORY if fmt == "tum" else GAUSSIANS
        if not folder.file(name).is_file():
            raise InputError(f"{run}: the run has no {name}")
        with open(folder.file(name), "rb") as src, atomic_write(out, "wb") as dst:
            shutil.copyfileobj(src, dst)
        return out
    names = _image_names(len(ts))
    frames = _image_frames(folder, len(ts)) if images else None
    cloud = read_gaussian_ply(folder.file(GAUSSIANS)) if fmt == "colmap" and folder.file(GAUSSIANS).is_file() else None
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        if fmt == "colmap":
            imgs = [ColmapImage(k + 1, names[k], 1, np.linalg.inv(poses_c2w[k])) for k in range(len(ts))]
            model = ColmapModel({1: ColmapCamera.pinhole(1, intr)}, imgs)
            if cloud is not None:
                model.points_xyz = cloud.means.numpy().astype(np.float64)
                model.points_rgb = (cloud.colors.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
            write_colmap_model(stage / "sparse" / "0", model)
        else:  # nerfstudio
            write_nerfstudio(stage / "transforms.json", intr, [f"images/{n}" for n in names], poses_c2w)
        if frames is not None:
            _write_images(frames, stage / "images", names)
        if out.is_dir():
            out.rmdir()  # empty (checked): the complete export takes its place
        os.replace(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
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
