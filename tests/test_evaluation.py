"""Trajectory metrics: equal to evo's on the shared TUM trajectories, the paper protocol, Spearman."""

import numpy as np
import pytest
import torch

from rrto_slam.evaluation import (
    associate_trajectories,
    evaluate_trajectory,
    paper_metrics,
    relative_errors,
    rotation_angle,
    spearman,
)
from rrto_slam.file_interface import read_tum_trajectory
from rrto_slam.geometry import se3_exp

PAIRS = [("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt"),
         ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt"),
         ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt")]


def _evo(ref_path, est_path, align, delta=1):
    from evo.core import metrics, sync
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(str(ref_path))
    est = file_interface.read_tum_trajectory_file(str(est_path))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    if align != "none":
        est.align(ref, correct_scale=(align == "sim3"))
    out = {"pairs": ref.num_poses}
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    out["ate"] = ape.get_statistic(metrics.StatisticsType.rmse)
    for name, rel in (("rpe_t", metrics.PoseRelation.translation_part),
                      ("rpe_r", metrics.PoseRelation.rotation_angle_deg)):
        rpe = metrics.RPE(rel, delta=delta, delta_unit=metrics.Unit.frames, all_pairs=False)
        rpe.process_data((ref, est))
        out[name] = rpe.get_statistic(metrics.StatisticsType.rmse)
    return out


@pytest.mark.parametrize("ref_name, est_name", PAIRS)
@pytest.mark.parametrize("align", ["se3", "sim3", "none"])
def test_metrics_equal_evo(evo_trajectories, ref_name, est_name, align):
    pytest.importorskip("evo")
    ts_ref, ref = read_tum_trajectory(evo_trajectories / ref_name)
    ts_est, est = read_tum_trajectory(evo_trajectories / est_name)
    est_m, ref_m = associate_trajectories(ts_est, est, ts_ref, ref, max_diff=0.01)
    ours = evaluate_trajectory(est_m, ref_m, align=align, delta=1)
    theirs = _evo(evo_trajectories / ref_name, evo_trajectories / est_name, align)
    assert ours.pairs == theirs["pairs"]
    assert ours.ate_rmse == pytest.approx(theirs["ate"], abs=1e-6)
    assert ours.rpe_trans_rmse == pytest.approx(theirs["rpe_t"], abs=1e-6)
    assert ours.rpe_rot_rmse_deg == pytest.approx(theirs["rpe_r"], abs=1e-6)


def _random_path(n, seed):
    gen = torch.Generator().manual_seed(seed)
    poses = [np.eye(4)]
    for _ in range(n - 1):
        step = se3_exp(torch.cat([0.05 * torch.randn(3, generator=gen, dtype=torch.float64),
                                  0.1 * torch.randn(3, generator=gen, dtype=torch.float64)])).numpy()
        poses.append(poses[-1] @ step)
    return np.stack(poses)


def test_sim3_alignment_removes_an_exact_similarity_and_the_paper_protocol_is_scale_free():
    ref = _random_path(30, 0)
    sim_r = se3_exp(torch.tensor([0.3, -0.5, 1.0, 0, 0, 0], dtype=torch.float64)).numpy()[:3, :3]
    est = ref.copy()
    est[:, :3, 3] = 2.5 * ref[:, :3, 3] @ sim_r.T + np.array([1.0, -2.0, 0.5])
    est[:, :3, :3] = sim_r @ ref[:, :3, :3]
    m = evaluate_trajectory(est, ref, "sim3")
    assert m.ate_rmse < 1e-9 and m.rpe_trans_rmse < 1e-9 and m.rpe_rot_rmse_deg < 1e-6
    assert evaluate_trajectory(est, ref, "se3").ate_rmse > 0.1
    assert all(v < 1e-7 for v in paper_metrics(est, ref))
    # a perturbed estimate: the paper figures do not depend on the scale of either trajectory
    noisy = est.copy()
    noisy[:, :3, 3] += np.random.default_rng(0).normal(0, 0.05, (30, 3))
    a = paper_metrics(noisy, ref)
    ref_scaled = ref.copy()
    ref_scaled[:, :3, 3] *= 7.0
    assert np.allclose(a, paper_metrics(noisy, ref_scaled), rtol=1e-9)


def test_relative_errors_and_angles():
    ref = _random_path(10, 1)
    est = ref.copy()
    bump = se3_exp(torch.tensor([0, 0, np.radians(2.0), 0.01, 0, 0], dtype=torch.float64)).numpy()
    est[5:] = ref[5] @ bump @ np.linalg.inv(ref[5]) @ ref[5:]  # a 2 degree, 1 cm error between frames 4 and 5
    t_err, r_err = relative_errors(est, ref, 1)
    assert np.allclose(np.delete(t_err, 4), 0, atol=1e-12)
    assert t_err[4] == pytest.approx(np.linalg.norm(bump[:3, 3]), rel=1e-9)
    assert r_err[4] == pytest.approx(2.0, rel=1e-9)
    angles = np.array([0.0, 1e-9, 0.3, np.pi - 1e-9, np.pi])
    rots = se3_exp(torch.from_numpy(np.stack([np.r_[0, 0, a, 0, 0, 0] for a in angles]))).numpy()[:, :3, :3]
    assert np.allclose(rotation_angle(rots), angles, atol=1e-12)


def test_spearman_matches_scipy():
    scipy_stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    a = rng.normal(size=40)
    b = np.round(a + rng.normal(size=40), 1)  # with ties
    assert spearman(a, b) == pytest.approx(scipy_stats.spearmanr(a, b).statistic, abs=1e-12)
    assert spearman([1, 2, 3, np.nan], [3, 2, 1, 0]) == pytest.approx(-1.0)


def test_trajectory_associates_as_evo_and_feeds_the_metrics():
    from rrto_slam.evaluation import evaluate_trajectory
    from rrto_slam.trajectory import Trajectory

    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, 0, 3] = np.arange(5) * 0.1
    ref = Trajectory(np.arange(5) * 0.1, poses)
    est = Trajectory(np.array([0.003, 0.1, 0.25, 0.302]), poses[[0, 1, 2, 3]])
    a, b = est.associate(ref, max_diff=0.01)  # 0.25 has no partner within 10 ms
    assert a.timestamps.tolist() == [0.003, 0.1, 0.302] and np.allclose(b.timestamps, [0.0, 0.1, 0.3])
    assert ref.path_length() == pytest.approx(0.4)
    moved = Trajectory(ref.timestamps, ref.poses.copy())
    moved.poses[:, :3, 3] = 2.0 * moved.poses[:, :3, 3] + np.array([1.0, -2.0, 0.5])  # scaled and shifted
    assert np.allclose(moved.aligned_to(ref, "sim3").positions, ref.positions, atol=1e-9)
    assert not np.allclose(moved.aligned_to(ref, "se3").positions, ref.positions, atol=1e-3)
    m = evaluate_trajectory(ref, ref, "se3")
    assert m.ate_rmse < 1e-12 and m.reference_path_length == pytest.approx(0.4) and m.ate_percent_of_path == 0.0


def test_a_clock_offset_of_the_estimate_is_removed_by_t_offset(tmp_path, capsys):
    """``eval --t-offset``: an estimate stamped 0.1 s late against its reference (three frames at 30 Hz, as a camera
    clock ahead of the motion capture's) is associated with the wrong poses; shifted back, it is the reference."""
    import json

    from conftest import chain

    from rrto_slam.cli import main
    from rrto_slam.file_interface import write_tum_trajectory

    c2w = np.stack([np.linalg.inv(p) for p in chain(40, seed=2)])
    ts = 100.0 + np.arange(40) / 30.0
    write_tum_trajectory(tmp_path / "ref.txt", ts, c2w)
    write_tum_trajectory(tmp_path / "est.txt", ts + 0.1, c2w)
    runs = {}
    for offset in ("0", "-0.1"):
        assert main(["eval", str(tmp_path / "est.txt"), "--gt", str(tmp_path / "ref.txt"), "--align", "se3",
                     "--t-offset", offset, "--json"]) == 0
        runs[offset] = json.loads(capsys.readouterr().out)
    assert runs["0"]["ate_rmse"] > 0.01 and runs["0"]["evaluated_frames"] == 37  # three frames stamped past the end
    assert runs["-0.1"]["ate_rmse"] < 1e-6 and runs["-0.1"]["evaluated_frames"] == 40
    assert runs["-0.1"]["t_offset"] == -0.1
    # a run folder's own source, or a dataset folder, pairs its reference by frame: the offset needs the file
    for gt in ([], ["--gt", str(tmp_path)]):
        assert main(["eval", str(tmp_path / "est.txt"), *gt, "--t-offset", "0.01"]) == 2
        assert "--t-offset re-associates" in capsys.readouterr().err
