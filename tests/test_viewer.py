"""``rrto-slam view``: what it reads of a run, the server, and the page in a real (headless) browser."""

import json
import os
import re
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from rrto_slam.cli import main

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    from rrto_slam.synthetic import write_sequence

    out = tmp_path_factory.mktemp("view") / "seq"
    write_sequence(out, frames=6, width=80, height=60, seed=0, video=False)
    return out


@pytest.fixture(scope="module")
def run(seq):
    assert main(["track", str(seq), "--out", str(seq.parent / "run"), "--config", "fast", "--no-progress"]) == 0
    return seq.parent / "run"


def test_the_scene_is_the_run(run):
    from rrto_slam.file_interface import read_tum_trajectory
    from rrto_slam.viewer import confidence_colour, load_run_scene

    scene = load_run_scene(run)
    _, poses = read_tum_trajectory(run / "trajectory.txt")
    assert np.allclose(scene.poses_c2w, poses) and len(scene.thumbnails) == 6
    assert scene.thumbnails[0].shape == (60, 80, 3) and scene.thumbnails[0].dtype == np.uint8
    assert scene.confidences[0] is None and all(0 <= c <= 1 for c in scene.confidences[1:])
    # every Gaussian knows the frame that inserted it (gaussians.ply's `frame` property): the map grows with k
    assert scene.born.min() == 0 and scene.born.max() <= 5 and len(scene.born) == len(scene.centers)
    assert np.all(np.linalg.eigvalsh(scene.covariances) > 0)
    # the reference, aligned onto the run's cameras, lies on them to within the run's error (about 1 mm here)
    gap = np.linalg.norm(scene.reference_c2w[:, :3, 3] - scene.poses_c2w[:, :3, 3], axis=1)
    assert gap.max() < 0.01 and 0 < scene.numbers["ATE (m, Sim(3))"] < 0.01
    assert scene.numbers["between factors"] + scene.numbers["weak factors"] == 5
    assert confidence_colour(0.0)[0] > 200 > confidence_colour(1.0)[0] and confidence_colour(1.0)[1] > 150


def test_loop_edges_are_drawn_between_their_cameras(run, tmp_path):
    """run.json's accepted loop edges (keyframe indices) become segments between their frames' cameras."""
    import json
    import shutil

    from rrto_slam.viewer import RunViewer, load_run_scene

    looped = tmp_path / "looped"
    shutil.copytree(run, looped)
    meta = json.loads((looped / "run.json").read_text())
    meta["loops"] = {"checked": 1, "accepted": 1, "rejected": 0, "edges": [{"from": 0, "to": 5, "c": 0.9}],
                     "rejections": []}
    (looped / "run.json").write_text(json.dumps(meta))
    scene = load_run_scene(looped, thumbnails=False)
    assert scene.loops == [(0, 5)] and scene.numbers["loop edges"] == 1
    viewer = RunViewer()
    try:
        viewer.show(scene)
        assert "/loops" in viewer.node_names()
    finally:
        viewer.stop()


def test_the_time_slider_shows_the_run_up_to_frame_k(run):
    from rrto_slam.viewer import RunViewer, load_run_scene

    viewer = RunViewer()
    try:
        viewer.show(load_run_scene(run, thumbnails=False))
        names = viewer.node_names()
        assert [n for n in names if n.startswith("/cameras/")] == [f"/cameras/{k:05d}" for k in range(6)]
        assert {"/trajectory", "/reference", "/map/00000-00000"} <= set(names)
        assert "/loops" not in names  # six frames: no loop to close
        viewer.show_until(2)
        shown = {n for n in names if viewer.nodes[n].visible}
        assert {f"/cameras/{k:05d}" for k in range(3)} <= shown and "/cameras/00003" not in shown
        assert "/map/00002-00002" in shown and "/map/00003-00003" not in shown
    finally:
        viewer.stop()


def test_view_answers_over_http_and_ctrl_c_ends_it_with_0(run):
    # SIGINT's default handler, as at a terminal (a background shell's child inherits it ignored)
    cmd = [sys.executable, "-c", "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
           "from rrto_slam.cli import main; sys.exit(main(sys.argv[1:]))", "view", str(run)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        line = proc.stdout.readline()
        url = re.search(r"http://\S+", line).group(0)
        assert int(url.rsplit(":", 1)[1]) >= 8080  # the first free port from 8080
        with urllib.request.urlopen(url, timeout=10) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0, proc.stderr.read()[-2000:]
    finally:
        proc.kill()
    with pytest.raises(OSError):
        urllib.request.urlopen(url, timeout=2)  # stopped: nothing answers there


def test_a_taken_port_and_a_folder_without_a_run_are_one_line(run, tmp_path, capsys):
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        port = sock.getsockname()[1]
        assert main(["view", str(run), "--port", str(port)]) == 2
    assert f"--port {port}: cannot listen" in capsys.readouterr().err
    assert main(["view", str(tmp_path)]) == 2
    assert "not a run folder" in capsys.readouterr().err


@pytest.mark.slow
def test_the_page_draws_the_scene_in_a_browser(run, tmp_path):
    from viewer_screenshot import find_browser

    if find_browser() is None:
        pytest.skip("no chromium: tools/install_system_deps.sh installs Debian's chromium package")
    import cv2

    shot = tmp_path / "view.png"
    res = subprocess.run([sys.executable, str(ROOT / "tools" / "viewer_screenshot.py"), str(run), "--out", str(shot),
                          "--size", "800x600"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    info = json.loads(res.stdout.splitlines()[-1])
    assert {"/cameras/00000", "/cameras/00005", "/reference", "/trajectory"} <= set(info["nodes"])
    img = cv2.imread(str(shot))[:, :, ::-1].astype(int)
    assert img.shape == (600, 800, 3)
    # the 3D view left of the panel and below the browser's software-rendering notice: the splats are drawn there,
    # in the scene's colours, where the page's background is plain white
    view = img[200:520, 0:460]
    drawn = (np.abs(view - 255).sum(axis=2) > 60).mean()
    colourful = ((view.max(axis=2) - view.min(axis=2)) > 60).mean()
    assert drawn > 0.05 and colourful > 0.02, (drawn, colourful)


def test_the_live_viewer_follows_the_run(seq):
    from rrto_slam.config import load_config
    from rrto_slam.data import open_source
    from rrto_slam.pipeline import track_sequence
    from rrto_slam.viewer import LiveViewer

    viewer = LiveViewer(map_every=2)
    seen = []

    def watch(tracker, rec, frame):
        viewer(tracker, rec, frame)
        seen.append((len(tracker.records), sorted(n for n in viewer.nodes if n.startswith("/cameras/"))))

    try:
        res = track_sequence(open_source(seq), load_config("fast"), None, progress=False, on_frame=watch)
        # a camera per tracked frame as it is committed, and the map from the first frame on
        assert [n for n, _ in seen] == list(range(1, 7))
        assert all(cams == [f"/cameras/{k:05d}" for k in range(n)] for n, cams in seen)
        assert "/map/live" in viewer.nodes
        assert viewer._frame.image.shape == (60, 160, 3)  # the frame beside the map's render at its pose
        assert "frame 6 of 6" in viewer._numbers.content
        viewer.finish()  # every camera at its final pose
        pos = viewer.nodes["/cameras/00005"].position
        assert np.allclose(pos, res.poses_c2w[5][:3, 3], atol=1e-5)
    finally:
        viewer.stop()


def test_track_view_serves_while_tracking_and_stays_until_ctrl_c(seq, tmp_path):
    cmd = [sys.executable, "-c", "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
           "from rrto_slam.cli import main; sys.exit(main(sys.argv[1:]))", "track", str(seq), "--out",
           str(tmp_path / "run"), "--config", "fast", "--no-progress", "--view"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        url = re.search(r"http://\S+", proc.stdout.readline()).group(0)
        with urllib.request.urlopen(url, timeout=10) as page:
            assert page.status == 200
        lines = [proc.stdout.readline() for _ in range(3)]  # tracked ..., ATE ..., stays at ...
        assert lines[0].startswith("tracked 6/6 frames") and "stays at" in lines[2], lines
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0, proc.stderr.read()[-2000:]
    finally:
        proc.kill()
    assert json.loads((tmp_path / "run" / "run.json").read_text())["status"] == "complete"
