"""COLMAP on the same frames, through pycolmap: the row ``compare --with-colmap`` adds.

The tool a user would run instead of a COLMAP-free tracker: SIFT features on the CPU, sequential matching (the
frames are a video-like sequence), incremental mapping. The frames are the ones the variants track (same stride
and frame cap, undistorted where the input has a lens model), at native size unless a width is given. Where the
input's intrinsics are known (given, or found in a calibration file) they are one fixed PINHOLE camera that bundle
adjustment leaves alone; where rrto-slam itself would have guessed them, COLMAP estimates its own (a SIMPLE_RADIAL
camera from the image size) and refines it. COLMAP is monocular: its poses are scored after the same Sim(3)
alignment as every row. Frames it leaves unregistered are missing in the row (``registered`` N of M), never
filled in.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rrto_slam.data import FrameSource
from rrto_slam.errors import InputError
from rrto_slam.file_interface import ColmapCamera, write_rgb_image

log = logging.getLogger(__name__)


@dataclass
class ColmapResult:
    poses_c2w: list[np.ndarray | None]  # one per frame of the source, None where COLMAP did not register it
    seconds_per_frame: float  # extraction, matching and mapping, over all frames
    size: tuple[int, int]  # the image size COLMAP saw
    fixed_intrinsics: bool
    focal: float | None = None  # the focal length of COLMAP's camera (pixels at ``size``), None without a model

    @property
    def registered(self) -> int:
        return sum(p is not None for p in self.poses_c2w)


def colmap_source(source: FrameSource, width: int | None = None) -> FrameSource:
    """``source``'s frames (same stride, frame cap, undistortion) at native size, or ``width`` pixels wide."""
    try:
        return source.at_width(width)
    except InputError as exc:
        raise InputError(f"--colmap-{exc}") from None


def run_colmap(source: FrameSource, workdir: Path, width: int | None = None) -> ColmapResult:
    """COLMAP's poses for each frame of ``source`` (see the module). ``workdir`` keeps the images, the database
    and the sparse model (``sparse/0``, the largest reconstruction) for the user to open."""
    from rrto_slam.file_interface import pycolmap

    if not log.isEnabledFor(logging.DEBUG):  # COLMAP's own progress lines only with --debug
        pycolmap.logging.minloglevel = max(int(pycolmap.logging.minloglevel), 1)
    src = colmap_source(source, width)
    workdir = Path(workdir)
    images, sparse, db = workdir / "images", workdir / "sparse", workdir / "database.db"
    for p in (images, sparse):
        shutil.rmtree(p, ignore_errors=True)
    db.unlink(missing_ok=True)
    images.mkdir(parents=True)
    names = _write_images(src, images)
    fixed = not source.intrinsics_guessed
    reader, extraction, pipeline = colmap_options(src.intrinsics if fixed else None)
    log.info("COLMAP: %d frames at %dx%d, %s", len(names), *src.resolution,
             "fixed PINHOLE intrinsics" if fixed else "intrinsics estimated by COLMAP")
    t0 = time.perf_counter()
    pycolmap.extract_features(db, images, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    pycolmap.match_sequential(db, device=pycolmap.Device.cpu)
    sparse.mkdir()
    models = pycolmap.incremental_mapping(db, images, sparse, options=pipeline)
    seconds = time.perf_counter() - t0
    best, poses = reconstruction_poses(models, names)
    if best is not None:
        _keep_only(sparse, best)
    focal = float(next(iter(models[best].cameras.values())).mean_focal_length()) if best is not None else None
    result = ColmapResult(poses, seconds / max(len(names), 1), src.resolution, fixed, focal)
    log.info("COLMAP: %d of %d frames registered, %.2f s/frame", result.registered, len(names),
             result.seconds_per_frame)
    return result


def reconstruction_poses(models: dict, names: list[str]) -> tuple[int | None, list[np.ndarray | None]]:
    """The key of the reconstruction among ``models`` (pycolmap's incremental mapping) that registers the most
    images, and the camera-to-world pose of each image of ``names`` in it (``None`` where it is not registered)."""
    poses: list[np.ndarray | None] = [None] * len(names)
    if not models:
        return None, poses
    best = max(models, key=lambda i: models[i].num_reg_images())
    index = {name: k for k, name in enumerate(names)}
    for image in models[best].images.values():
        if image.has_pose:
            w2c = np.eye(4)
            w2c[:3] = image.cam_from_world().matrix()
            poses[index[image.name]] = np.linalg.inv(w2c)
    return best, poses


def colmap_options(intrinsics=None):
    """pycolmap's reader, extraction and mapping options: ``intrinsics`` (at the size COLMAP sees) as one fixed
    PINHOLE camera, or ``None`` for COLMAP's own camera (SIMPLE_RADIAL from the image size, refined)."""
    from rrto_slam.file_interface import pycolmap

    reader = pycolmap.ImageReaderOptions()
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = os.cpu_count() or 1
    pipeline = pycolmap.IncrementalPipelineOptions()
    pipeline.num_threads = os.cpu_count() or 1
    pipeline.random_seed = 0
    if intrinsics is not None:
        reader.camera_model = "PINHOLE"
        reader.camera_params = ",".join(f"{v:.10g}" for v in ColmapCamera.pinhole(1, intrinsics).params)
        pipeline.ba_refine_focal_length = False
        pipeline.ba_refine_principal_point = False
        pipeline.ba_refine_extra_params = False
    return reader, extraction, pipeline


def _write_images(src: FrameSource, folder: Path) -> list[str]:
    names = [f"{k:06d}.png" for k in range(len(src))]
    for name, frame in zip(names, src):
        write_rgb_image(folder / name, frame.rgb)
    return names


def _keep_only(sparse: Path, best: int) -> None:
    """``sparse/0`` is the reconstruction the row scores; COLMAP's other (smaller) models are removed."""
    for d in sparse.iterdir():
        if d.is_dir() and d.name != str(best):
            shutil.rmtree(d)
    if best != 0:
        (sparse / str(best)).rename(sparse / "0")
