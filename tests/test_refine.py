"""`rrto-slam refine`: the run's Gaussians trained at another resolution on its tracked frames."""

from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from rrto_slam.cli import main
from rrto_slam.config import RefineConfig
from rrto_slam.errors import InputError
from rrto_slam.file_interface import read_gaussian_ply, read_tum_trajectory
from rrto_slam.mapping.global_map import GlobalMap
from rrto_slam.refine import refine_run, resume_refine
from rrto_slam.run_folder import RunFolder

FAST = ["--config", "fast", "--no-progress", "--set", "local.max_iters=3", "--set", "mapping.replay_iters=1"]
# a short schedule: densify from 10 every 10, the curve every 10 (no opacity reset: 3DGS needs a hundred steps
# or more to recover from one, test_opacity_reset has it)
QUICK = RefineConfig(iters=30, densify_from=10, densify_every=10, densify_until=0.8, opacity_reset_every=0,
                     checkpoint_every=0)


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    """A synthetic 80x60 sequence tracked at 40x30 with a held-out view (position 4)."""
    from rrto_slam.synthetic import write_sequence

    root = tmp_path_factory.mktemp("refine")
    seq = root / "seq"
    write_sequence(seq, frames=10, width=80, height=60, seed=4, motion="smooth", video=False)
    run = root / "run"
    assert main(["track", str(seq), "--out", str(run), "--resolution", "40x30", "--eval-views", *FAST]) == 0
    return seq, run


def _views(doc):
    return [v["psnr"] for v in doc["novel_views"]["views"]]


def test_refine_trains_at_native_size_and_scores_the_held_out_view(tracked, tmp_path):
    seq, run = tracked
    doc = refine_run(run, tmp_path / "r", QUICK, progress=False)
    r = doc["refine"]
    assert (r["width"], r["height"], r["iterations_done"]) == (80, 60, 30)
    assert doc["status"] == "complete" and doc["refined_from"] == str(run)
    # the held-out view is scored at the refined size, as --eval-views scores it
    assert len(doc["novel_views"]["views"]) == 1 and doc["novel_views"]["views"][0]["position"] == 4
    render = cv2.imread(str(tmp_path / "r" / "novel_views" / "000004.render.png"))
    assert render.shape == (60, 80, 3)
    # training lowers the loss, and the held-out view is better than from the starting model
    curve = [p["loss"] for p in r["curve"]]
    assert len(curve) == 3 and curve[-1] < curve[0]
    start = refine_run(run, tmp_path / "r0", replace(QUICK, iters=1), progress=False)
    assert _views(doc)[0] > _views(start)[0] + 0.5, (_views(doc), _views(start))
    # the run folder: the scene, the tracking run's trajectory and frames, and no checkpoint left
    cloud = read_gaussian_ply(tmp_path / "r" / "gaussians.ply")
    assert len(cloud) == doc["gaussians"] and cloud.sh_rest is None
    assert np.array_equal(read_tum_trajectory(tmp_path / "r" / "trajectory.txt")[1],
                          read_tum_trajectory(run / "trajectory.txt")[1])
    assert (tmp_path / "r" / "frames.csv").read_text() == (run / "frames.csv").read_text()
    assert not (tmp_path / "r" / "checkpoint.pt").exists()
    meta = json.loads((tmp_path / "r" / "run.json").read_text())
    assert meta["ate_rmse"] == pytest.approx(json.loads((run / "run.json").read_text())["ate_rmse"], rel=1e-6)


def test_refine_resumes_to_the_model_an_uninterrupted_run_ends_with(tracked, tmp_path, monkeypatch):
    _, run = tracked
    settings = replace(QUICK, checkpoint_every=10)
    whole = refine_run(run, tmp_path / "whole", settings, progress=False)
    step = GlobalMap.train_step
    calls = {"n": 0}

    def interrupted(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] == 25:
            raise KeyboardInterrupt
        return step(self, *a, **kw)

    monkeypatch.setattr(GlobalMap, "train_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        refine_run(run, tmp_path / "cut", settings, progress=False)
    monkeypatch.setattr(GlobalMap, "train_step", step)
    assert RunFolder(tmp_path / "cut").read_meta()["status"] == "interrupted"
    assert (tmp_path / "cut" / "checkpoint.pt").is_file()
    resumed = resume_refine(tmp_path / "cut", progress=False)
    assert resumed["refine"]["iterations_done"] == 30
    assert (tmp_path / "cut" / "gaussians.ply").read_bytes() == (tmp_path / "whole" / "gaussians.ply").read_bytes()
    assert _views(resumed) == _views(whole)


def test_refine_refuses_when_memory_would_not_suffice(tracked, tmp_path, monkeypatch):
    _, run = tracked
    monkeypatch.setattr("rrto_slam.refine.available_memory", lambda: 2**20)
    with pytest.raises(InputError, match=r"refine at 80x60: about \d+ MiB needed for ~[\d,]+ Gaussians and 9 "
                                         "frames, 1 MiB available"):
        refine_run(run, tmp_path / "r", QUICK, progress=False)
    assert not (tmp_path / "r").exists()


def test_refine_raises_the_sh_degree_into_a_3dgs_ply(tracked, tmp_path):
    _, run = tracked
    refine_run(run, tmp_path / "r", replace(QUICK, iters=12, sh_degree=2, sh_every=5), progress=False)
    header = (tmp_path / "r" / "gaussians.ply").read_bytes()[:3000].split(b"end_header")[0].decode()
    rest = [line for line in header.splitlines() if line.startswith("property float f_rest_")]
    assert len(rest) == 24 and rest[-1] == "property float f_rest_23"  # degree 2: 8 coefficients x 3 channels
    cloud = read_gaussian_ply(tmp_path / "r" / "gaussians.ply")
    assert cloud.sh_degree == 2
    assert float(cloud.sh_rest[:, 3:].abs().max()) > 0  # the second band learnt after iteration 10


def test_refine_joint_poses_move_every_pose_but_the_first(tracked, tmp_path):
    _, run = tracked
    doc = refine_run(run, tmp_path / "r", replace(QUICK, poses="joint", lr_pose=1e-3), progress=False)
    _, before = read_tum_trajectory(run / "trajectory.txt")
    _, after = read_tum_trajectory(tmp_path / "r" / "trajectory.txt")
    assert np.allclose(after[0], before[0], atol=1e-9)
    moved = np.abs(after[1:] - before[1:]).reshape(len(after) - 1, -1).max(1)
    assert (moved > 1e-5).all(), moved
    assert "ate_rmse" in doc  # scored afresh against the reference


def test_refine_from_reference_poses_trains_at_them(tracked, tmp_path):
    seq, run = tracked
    refine_run(run, tmp_path / "r", replace(QUICK, iters=3, poses_from="reference"), progress=False)
    src = RunFolder(run).reopen_source()
    refs = src.frame_references()
    want = np.stack([refs[p] for p in range(len(src)) if p not in RunFolder(run).held_out_positions()])
    _, got = read_tum_trajectory(tmp_path / "r" / "trajectory.txt")
    assert np.abs(got - want).max() < 1e-6


def test_refine_command_line(tracked, tmp_path, capsys):
    seq, run = tracked
    out = tmp_path / "r"
    assert main(["refine", str(run), "--iters", "3", "--resolution", "80x60", "--out", str(out), "--no-progress"]) == 0
    said = capsys.readouterr().out
    assert "at 80x60 over 3 iterations" in said and "held-out views: PSNR" in said
    assert main(["eval", str(out), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert metrics["psnr"] == pytest.approx(json.loads((out / "run.json").read_text())["novel_views"]["psnr"])
    assert main(["refine", str(run), "--resolution", "70x60", "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    assert "the input is 80x60, so 70 pixels wide is 70x52" in capsys.readouterr().err
    assert main(["refine", str(out), "--iters", "3", "--no-progress"]) == 2
    assert "a refined run" in capsys.readouterr().err
    assert main(["refine", str(run), "--set", "tracking.lr=1", "--no-progress"]) == 2
    assert "refine.KEY=VALUE only" in capsys.readouterr().err


def test_track_refine_iters_writes_the_refined_run_beside(tracked, tmp_path):
    seq, _ = tracked
    run = tmp_path / "run"
    assert main(["track", str(seq), "--out", str(run), "--resolution", "40x30", "--max-frames", "6", "--eval-views",
                 "--refine-iters", "4", *FAST]) == 0
    meta = json.loads((run / "refined" / "run.json").read_text())
    assert meta["refine"]["iterations_done"] == 4 and (meta["refine"]["width"], meta["refine"]["height"]) == (80, 60)
    assert torch.is_tensor(read_gaussian_ply(run / "refined" / "gaussians.ply").means)


def test_opacity_reset_caps_opacities_and_clears_their_moments():
    from rrto_slam.camera import Intrinsics
    from rrto_slam.config import MappingConfig
    from rrto_slam.render import GaussianCloud

    cam = Intrinsics(40.0, 40.0, 19.5, 14.5, 40, 30)
    gmap = GlobalMap(cam, MappingConfig(), backend="cpu")
    pts = torch.rand(200, 3, dtype=torch.float32) - 0.5
    pts[:, 2] += 2.0
    gmap.start_from(GaussianCloud.from_points(pts, torch.rand(200, 3), torch.full((200,), 0.05)),
                    torch.zeros(200, dtype=torch.long))
    gmap.train_step(torch.rand(30, 40, 3), torch.eye(4))
    st = gmap.opt.state[gmap.cloud.opacity_logits]
    assert float(st["exp_avg"].abs().max()) > 0
    gmap.reset_opacity(0.01)
    assert float(gmap.cloud.opacities.detach().max()) <= 0.01 + 1e-6
    assert float(st["exp_avg"].abs().max()) == 0 and float(st["exp_avg_sq"].abs().max()) == 0


def test_compare_refine_iters_scores_the_refined_scenes(tracked, tmp_path):
    seq, _ = tracked
    out = tmp_path / "cmp"
    assert main(["compare", str(seq), "--variants", "photometric", "--out", str(out), "--resolution", "40x30",
                 "--max-frames", "6", "--eval-views", "--refine-iters", "3", *FAST]) == 0
    row = json.loads((out / "compare.json").read_text())[0]
    refined = json.loads((out / "photometric" / "refined" / "run.json").read_text())
    assert row["refined"] == "80x60, 3 iterations"
    # scored on the frames it tracked (the held-out one has no pose of its own), as the run scores itself
    assert row["ate_rmse"] == pytest.approx(json.loads((out / "photometric" / "run.json").read_text())["ate_rmse"])
    assert row["psnr"] == pytest.approx(refined["novel_views"]["psnr"])
    assert "after `rrto-slam refine`: photometric (80x60, 3 iterations)" in (out / "compare.md").read_text()


def test_holes_in_the_depth_are_filled_in_the_starting_model(tracked, tmp_path):
    """Where the sensor measured nothing (0 in the depth image) the starting model still covers the image: a hole
    would render black in every view that sees it."""
    import shutil

    from rrto_slam.data import open_source
    from rrto_slam.render import render

    seq, _ = tracked
    holed = tmp_path / "seq"
    shutil.copytree(seq, holed)
    for png in sorted((holed / "depth").glob("*.png")):
        depth = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        depth[20:40, 30:50] = 0  # the same 20x20 block unmeasured in every frame
        cv2.imwrite(str(png), depth)
    run = tmp_path / "run"
    assert main(["track", str(holed), "--out", str(run), "--resolution", "40x30", "--max-frames", "4", *FAST]) == 0
    refine_run(run, tmp_path / "r", replace(QUICK, iters=1), progress=False)
    cloud = read_gaussian_ply(tmp_path / "r" / "gaussians.ply")
    src = open_source(holed, max_frames=4)
    _, c2w = read_tum_trajectory(tmp_path / "r" / "trajectory.txt")
    with torch.no_grad():
        alpha = render(cloud, src.intrinsics, torch.linalg.inv(torch.from_numpy(c2w[0])).float()).alpha
    assert float(alpha[20:40, 30:50].min()) > 0.9


def test_a_run_without_sensor_depth_starts_from_its_own_map(tracked, tmp_path):
    seq, _ = tracked
    run = tmp_path / "run"
    assert main(["track", str(seq), "--out", str(run), "--resolution", "40x30", "--max-frames", "6", "--depth",
                 "geometric", *FAST]) == 0
    doc = refine_run(run, tmp_path / "r", replace(QUICK, iters=3), progress=False)
    assert doc["refine"]["start"]["from"] == "the run's map"
    assert doc["refine"]["start"]["gaussians"] == len(read_gaussian_ply(run / "gaussians.ply"))
    assert (doc["refine"]["width"], doc["refine"]["height"]) == (80, 60)


def test_a_failure_mid_run_keeps_the_scene_so_far_and_the_checkpoint(tracked, tmp_path, monkeypatch):
    from rrto_slam.errors import RrtoError

    _, run = tracked
    step = GlobalMap.train_step
    calls = {"n": 0}

    def failing(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] == 15:
            raise RuntimeError("not enough memory")
        return step(self, *a, **kw)

    monkeypatch.setattr(GlobalMap, "train_step", failing)
    out = tmp_path / "r"
    with pytest.raises(RrtoError, match=r"refinement stopped at iteration 15: RuntimeError: not enough memory; the "
                                        r"scene so far is in .*; continue from its last checkpoint with `rrto-slam "
                                        r"refine --resume"):
        refine_run(run, out, replace(QUICK, checkpoint_every=10), progress=False)
    monkeypatch.setattr(GlobalMap, "train_step", step)
    meta = RunFolder(out).read_meta()
    assert meta["status"] == "failed" and meta["refine"]["iterations_done"] == 14
    assert len(read_gaussian_ply(out / "gaussians.ply")) > 0 and (out / "checkpoint.pt").is_file()
    assert resume_refine(out, progress=False)["refine"]["iterations_done"] == 30
