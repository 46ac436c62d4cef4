"""End to end on a tiny synthetic sequence: run folder contents, exports and their round trips, CLI errors."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from rrto_slam.cli import main
from rrto_slam.config import load_config
from rrto_slam.data import open_source
from rrto_slam.errors import InputError
from rrto_slam.export import export_run
from rrto_slam.file_interface import (
    read_colmap_model,
    read_gaussian_ply,
    read_nerfstudio,
    read_tum_trajectory,
    write_gaussian_ply,
)
from rrto_slam.novel_views import lpips_scorer
from rrto_slam.pipeline import FRAME_COLUMNS, read_frames_csv, track_sequence
from rrto_slam.render import GaussianCloud


@pytest.fixture(scope="module")
def tiny_run(synth_smooth, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    src = open_source(synth_smooth, max_frames=6)
    cfg = load_config("fast")
    result = track_sequence(src, cfg, out, progress=False)
    return out, result, src


def test_run_folder_contents(tiny_run):
    out, result, src = tiny_run
    for name in ("trajectory.txt", "gaussians.ply", "run.json", "frames.csv"):
        assert (out / name).is_file(), name
    ts, poses = read_tum_trajectory(out / "trajectory.txt")
    assert len(ts) == 6 and np.allclose(ts, src.timestamps)
    assert np.allclose(poses[0], np.eye(4), atol=1e-9)  # P_0 = I
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "complete" and meta["variant"] == "rrto-graph"
    assert meta["frames_tracked"] == 6 and meta["frames_failed"] == 0
    for key in ("seconds_per_frame", "stage_seconds", "peak_rss_mb", "config", "versions"):
        assert key in meta
    assert meta["config"]["tracking"]["solver"] == "gn"
    rows = read_frames_csv(out / "frames.csv")
    assert len(rows) == 6 and list(rows[0]) == FRAME_COLUMNS
    assert int(rows[0]["gaussians"]) > 0


def test_tiny_run_tracks_the_synthetic_path(tiny_run):
    _, result, _ = tiny_run
    s = result.summary
    # 6 frames, ~15 cm of travel: the trajectory is within a few percent of the exact path
    assert s["reference_path_length"] > 0.1
    assert s["ate_percent_of_path"] < 5.0, s


def test_gaussian_ply_round_trip(tmp_path):
    gen = torch.Generator().manual_seed(0)
    n = 50
    cloud = GaussianCloud(torch.randn(n, 3, generator=gen), torch.randn(n, 4, generator=gen),
                          torch.randn(n, 3, generator=gen), torch.randn(n, generator=gen),
                          torch.rand(n, 3, generator=gen), torch.randn(n, 15, 3, generator=gen))
    write_gaussian_ply(tmp_path / "g.ply", cloud)
    header = (tmp_path / "g.ply").read_bytes()[:2000].split(b"end_header")[0].decode()
    for prop in ("x", "nx", "f_dc_0", "f_rest_44", "opacity", "scale_2", "rot_3"):
        assert f"property float {prop}\n" in header
    back = read_gaussian_ply(tmp_path / "g.ply")
    for k, v in cloud.tensors().items():
        assert torch.allclose(back.tensors()[k], v, atol=1e-6), k


def test_exports_round_trip(tiny_run, tmp_path):
    out, _, _ = tiny_run
    _, poses = read_tum_trajectory(out / "trajectory.txt")
    export_run(out, "tum", tmp_path / "t.txt")
    assert np.abs(read_tum_trajectory(tmp_path / "t.txt")[1] - poses).max() < 1e-6
    export_run(out, "colmap", tmp_path / "colmap")
    model = read_colmap_model(tmp_path / "colmap" / "sparse" / "0")
    c2w = np.stack([np.linalg.inv(im.world_to_camera) for im in model.images])
    assert np.abs(c2w - poses).max() < 1e-6
    import pycolmap  # and as COLMAP itself loads it

    rec = pycolmap.Reconstruction(tmp_path / "colmap" / "sparse" / "0")
    assert rec.num_reg_images() == len(poses) and rec.cameras[1].model.name == "PINHOLE"
    for im, pose in zip(model.images, poses):
        w2c = np.vstack([rec.find_image_with_name(im.name).cam_from_world().matrix(), [0, 0, 0, 1]])
        assert np.abs(np.linalg.inv(w2c) - pose).max() < 1e-6
    assert len(model.points_xyz) > 0 and (tmp_path / "colmap" / "images" / "frame_000005.png").is_file()
    export_run(out, "nerfstudio", tmp_path / "ns", images=False)
    intr, files, ns_poses = read_nerfstudio(tmp_path / "ns" / "transforms.json")
    assert np.abs(ns_poses - poses).max() < 1e-6 and files[0] == "images/frame_000000.png"
    meta = json.loads((out / "run.json").read_text())
    assert intr.fx == pytest.approx(meta["source"]["intrinsics"][0])
    export_run(out, "ply", tmp_path / "g.ply")
    assert len(read_gaussian_ply(tmp_path / "g.ply")) == meta["gaussians"]


def test_export_of_a_non_run_folder(tmp_path):
    with pytest.raises(InputError, match="not a run folder"):
        export_run(tmp_path, "tum", tmp_path / "x.txt")


@pytest.mark.parametrize("depth, message", [("sensor", "--depth sensor, but the input has no depth"),
                                            ("lidar", "depth: 'lidar' is not a depth source")])
def test_a_depth_source_a_plain_video_cannot_have_names_the_sources(synth_smooth, tmp_path, depth, message):
    """A plain video tracks with geometric depth by default (tests/test_geometric_depth.py); asking for sensor
    depth, or for a source that does not exist, is one line naming the ones there are."""
    res = subprocess.run([sys.executable, "-m", "rrto_slam.cli", "track", str(synth_smooth / "video.mp4"),
                          "--out", str(tmp_path / "run"), "--no-progress", "--depth", depth],
                         capture_output=True, text=True)
    assert res.returncode == 2
    assert message in res.stderr and "'geometric'" in res.stderr and "network:NAME" in res.stderr
    assert "Traceback" not in res.stderr and not (tmp_path / "run").exists()


def test_track_cli_prints_outputs_and_ate(synth_smooth, tmp_path, capsys):
    assert main(["track", str(synth_smooth), "--out", str(tmp_path / "run"), "--max-frames", "3",
                 "--config", "fast", "--no-progress", "--set", "mapping.replay_iters=1"]) == 0
    out = capsys.readouterr().out
    assert "tracked 3/3 frames" in out and str(tmp_path / "run") in out and "ATE RMSE" in out


def test_unwritable_out_is_a_clear_error(synth_smooth, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(InputError, match="cannot write the run folder"):
        track_sequence(open_source(synth_smooth, max_frames=2), load_config("fast"), blocker / "run", progress=False)


def test_a_frame_that_cannot_be_processed_keeps_what_was_tracked(tmp_path):

    from rrto_slam.errors import RrtoError
    from rrto_slam.synthetic import write_sequence

    seq = tmp_path / "seq"
    write_sequence(seq, frames=4, width=40, height=30, seed=1, video=False)
    png = bytearray((seq / "rgb" / "000002.png").read_bytes())  # header and last chunk intact, pixels corrupt
    png[60:-20] = bytes(len(png) - 80)
    (seq / "rgb" / "000002.png").write_bytes(bytes(png))
    with pytest.raises(RrtoError, match="after 2 of 4 frames .*source frame 2.*000002.png: not a readable image"):
        track_sequence(open_source(seq), load_config("fast"), tmp_path / "run", progress=False)
    meta = json.loads((tmp_path / "run" / "run.json").read_text())
    assert meta["status"] == "failed" and meta["frames_tracked"] == 2
    assert len(read_tum_trajectory(tmp_path / "run" / "trajectory.txt")[0]) == 2


def test_eval_a_run_folder_uses_its_own_source(tiny_run, capsys):
    out, result, _ = tiny_run
    assert main(["eval", str(out), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["pairs"] == 6
    assert metrics["ate_rmse"] == pytest.approx(result.summary["ate_rmse"], rel=1e-6)
    run_json = json.loads((out / "run.json").read_text())
    for key, value in metrics.items():  # one set of key names: every eval figure is in run.json under its name
        assert run_json[key] == (pytest.approx(value, rel=1e-6) if isinstance(value, float) else value), key


def test_held_out_views_are_scored(synth_smooth, tmp_path, capsys):
    from rrto_slam.geometry import se3_exp
    from rrto_slam.novel_views import interpolate_pose

    a = se3_exp(torch.tensor([0.1, 0.0, 0.0, 0.2, 0.0, 0.0], dtype=torch.float64))
    b = se3_exp(torch.tensor([0.3, 0.0, 0.0, 0.6, 0.0, 0.0], dtype=torch.float64))
    mid = se3_exp(torch.tensor([0.2, 0.0, 0.0, 0.4, 0.0, 0.0], dtype=torch.float64))
    assert torch.allclose(interpolate_pose(a, b, 0.5), mid, atol=1e-12)

    src = open_source(synth_smooth, max_frames=6)
    result = track_sequence(src, load_config("fast", ["eval_views=true"], variant="photometric"), tmp_path,
                            progress=False)
    s = result.summary
    assert s["held_out"] == 1 and s["frames_tracked"] == 5 and s["status"] == "complete"
    nv = s["novel_views"]
    assert [v["index"] for v in nv["views"]] == [src[4].index]
    assert nv["psnr"] > 25 and 0.8 < nv["ssim"] <= 1.0
    lp, reason = lpips_scorer()  # LPIPS where its weights are cached locally; never downloaded
    if lp is None:
        assert nv["lpips"] is None and nv["lpips_reason"] == reason
    else:
        assert 0 <= nv["lpips"] < 0.5
    for name in ("render", "gt"):
        assert (tmp_path / "novel_views" / f"{src[4].index:06d}.{name}.png").is_file()
    assert main(["eval", str(tmp_path), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["pairs"] == 5 and metrics["psnr"] == pytest.approx(nv["psnr"]) and metrics["lpips"] == nv["lpips"]



def test_a_run_stopped_while_its_views_are_scored_keeps_its_poses_and_resumes_there(synth_smooth, tmp_path,
                                                                                     monkeypatch):
    """SIGTERM while the held-out views are scored: the scoring stops at its next solver step, the tracked poses are
    written, run.json says ``interrupted``; ``--resume`` scores the views and nothing else."""
    import signal

    import rrto_slam.pipeline as pipeline
    from rrto_slam.checkpoint import load_checkpoint
    from rrto_slam.stopping import Terminated

    score = pipeline.evaluate_views

    def terminated_while_scoring(*args, **kwargs):
        signal.raise_signal(signal.SIGTERM)  # recorded; raised at the first solver iteration of the first view
        return score(*args, **kwargs)

    monkeypatch.setattr(pipeline, "evaluate_views", terminated_while_scoring)
    src = open_source(synth_smooth, max_frames=6)
    with pytest.raises(Terminated):
        track_sequence(src, load_config("fast", ["eval_views=true"], variant="photometric"), tmp_path, progress=False)
    doc = json.loads((tmp_path / "run.json").read_text())
    assert doc["status"] == "interrupted" and doc["error"] == "Terminated during the held-out views' scoring"
    assert "novel_views" not in doc and doc["frames_tracked"] == 5
    assert len(read_tum_trajectory(tmp_path / "trajectory.txt")[0]) == 5
    assert load_checkpoint(tmp_path)["loop"].next_position == 6  # every frame done: only the scoring is left
    monkeypatch.setattr(pipeline, "evaluate_views", score)
    result = pipeline.resume_run(tmp_path, progress=False)
    assert result.summary["status"] == "complete" and result.summary["novel_views"]["psnr"] > 25
    assert result.summary["novel_views"]["seconds"] > 0 and not (tmp_path / "checkpoint.pt").exists()


def test_overlapped_stages_give_the_same_run(synth_smooth, monkeypatch):
    """overlap_stages: the local model fitted beside tracking and the backward solve beside mapping give the run
    one after the other gives, to the bit."""
    import threading

    from rrto_slam.backend.rrto import Backend
    from rrto_slam.pipeline import Tracker

    where = []

    def spy(cls, name, label):
        fn = getattr(cls, name)

        def call(self, *args):
            where.append((label, threading.current_thread() is threading.main_thread()))
            return fn(self, *args)
        return call

    monkeypatch.setattr(Tracker, "_fit_local", spy(Tracker, "_fit_local", "_fit_local"))
    monkeypatch.setattr(Backend, "confidence", spy(Backend, "confidence", "_confidence"))
    src = open_source(synth_smooth, max_frames=5)
    runs = []
    for on in ("true", "false"):
        where.clear()
        runs.append(track_sequence(src, load_config("default", [f"overlap_stages={on}"]), progress=False))
        # frame 0's local model is fitted on the main thread (nothing to overlap), every other one beside
        assert sorted(set(where)) == ([("_confidence", False), ("_fit_local", False), ("_fit_local", True)]
                                      if on == "true" else [("_confidence", True), ("_fit_local", True)])
    (a, b) = runs
    assert np.array_equal(a.poses_c2w, b.poses_c2w)
    assert [c for c in a.confidences] == [c for c in b.confidences] and a.confidences[1] is not None
    for row_a, row_b in zip(a.rows, b.rows):
        assert {k: v for k, v in row_a.items() if k != "ms"} == {k: v for k, v in row_b.items() if k != "ms"}


def test_without_a_window_the_map_takes_a_frame_in_beside_the_next_one(synth_smooth, tmp_path, monkeypatch):
    """overlap_stages, photometric: nothing reads the map between a frame's update and the next frame's own, so the
    map takes frame k in on a thread of its own while frame k+1 is tracked; the run and the scene are the ones the
    stages one after the other give, to the bit."""
    import threading

    from rrto_slam.mapping.feed import MapFeed

    where = []
    real = MapFeed.take

    def spy(self, *args):
        where.append(threading.current_thread() is threading.main_thread())
        return real(self, *args)

    monkeypatch.setattr(MapFeed, "take", spy)
    src = open_source(synth_smooth, max_frames=5)
    runs = []
    for on in ("true", "false"):
        where.clear()
        cfg = load_config("default", [f"overlap_stages={on}", "checkpoint_every=2"], variant="photometric")
        runs.append(track_sequence(src, cfg, tmp_path / on, progress=False))
        assert where == [on == "false"] * 5
    (a, b) = runs
    assert np.array_equal(a.poses_c2w, b.poses_c2w)
    for row_a, row_b in zip(a.rows, b.rows):
        assert {k: v for k, v in row_a.items() if k != "ms"} == {k: v for k, v in row_b.items() if k != "ms"}
    assert a.rows[-1]["gaussians"] > a.rows[0]["gaussians"] > 0
    assert (tmp_path / "true" / "gaussians.ply").read_bytes() == (tmp_path / "false" / "gaussians.ply").read_bytes()


def test_a_map_update_that_fails_beside_the_next_frame_fails_the_run(synth_smooth, tmp_path, monkeypatch):
    """The map's own thread does not swallow an error: the run fails as it does with the stages one after the
    other, and keeps what it had tracked."""
    from rrto_slam.errors import RrtoError
    from rrto_slam.mapping.global_map import GlobalMap

    real = GlobalMap.add_frame
    calls = []

    def failing(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("out of Gaussians")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(GlobalMap, "add_frame", failing)
    src = open_source(synth_smooth, max_frames=5)
    for on in ("true", "false"):
        calls.clear()
        cfg = load_config("default", [f"overlap_stages={on}"], variant="photometric")
        with pytest.raises(RrtoError, match="out of Gaussians"):
            track_sequence(src, cfg, tmp_path / on, progress=False)
        meta = json.loads((tmp_path / on / "run.json").read_text())
        assert meta["status"] == "failed" and "out of Gaussians" in meta["error"]
        assert meta["frames_tracked"] >= 3


def test_the_next_frame_is_read_beside_the_current_one_one_read_at_a_time(synth_smooth):
    """With ``overlap_stages`` the loop's next frame is read on a thread of its own while the current one is
    tracked: each frame read once, in order, never two reads of the source at once (a video's decoder keeps state
    between reads), and a frame that fails to load raises where the loop asks for it, not before."""
    import threading
    import time

    from rrto_slam.pipeline import FrameReader

    src = open_source(synth_smooth, max_frames=4)
    reads, busy = [], threading.Lock()

    class Spied:
        def __getitem__(self, position):
            assert busy.acquire(blocking=False), "two reads of the source at once"
            try:
                time.sleep(0.01)
                if position == 3:
                    raise InputError("frame 3: not a readable image")
                reads.append((position, threading.current_thread() is threading.main_thread()))
                return src[position]
            finally:
                busy.release()

    reader = FrameReader(Spied(), background=True)
    first = reader.take(0, then=1)
    deadline = time.time() + 5
    while len(reads) < 2 and time.time() < deadline:  # frame 1 arrives without being asked for
        time.sleep(0.005)
    assert reads == [(0, False), (1, False)] and first.index == 0
    assert reader.peek(2).index == 2 and reader.take(1, then=2).index == 1
    assert reader.take(2, then=3).index == 2 and [p for p, _ in reads] == [0, 1, 2]
    with pytest.raises(InputError, match="frame 3"):
        reader.take(3)
    reader.close()
    plain = FrameReader(Spied(), background=False)
    reads.clear()
    assert plain.take(0, then=1).index == 0 and reads == [(0, True)]  # read when asked, on the caller's thread
