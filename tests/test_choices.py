"""What `track` picks with no options (rrto_slam/choices.py), and the camera it finds where none is given
(rrto_slam/self_calibration.py)."""

import json
import re
import shutil
from pathlib import Path

import pytest

from rrto_slam.choices import choose
from rrto_slam.synthetic import write_sequence

README = Path(__file__).resolve().parents[1] / "README.md"
FAST = ["--config", "fast", "--set", "local.max_iters=3", "--set", "mapping.replay_iters=1"]


def held_video(seq: Path, out: Path, fps: float, hold: int) -> Path:
    """``seq``'s frames as a video at ``fps`` with each frame held for ``hold`` frames (a long video of few
    renders: what the choices read is its size, rate and length), its intrinsics file beside it."""
    import cv2

    from rrto_slam.data import open_source

    src = open_source(seq)
    w, h = src.intrinsics.width, src.intrinsics.height
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for k in range(len(src)):
        bgr = cv2.cvtColor((src[k].rgb * 255).round().astype("uint8"), cv2.COLOR_RGB2BGR)
        for _ in range(hold):
            writer.write(bgr)
    writer.release()
    shutil.copy(seq / "video.intrinsics.txt", out.with_suffix(".intrinsics.txt"))
    return out


@pytest.mark.parametrize("native, fps, video, size, stride", [
    ((1920, 1080), 60.0, True, (160, 90), 10),
    ((640, 480), 30.0, True, (160, 120), 5),
    ((160, 120), None, False, (160, 120), 1),
])
def test_the_automatic_choices_are_the_readmes(native, fps, video, size, stride):
    """The three inputs the README names: a 1080p 60 fps video, a 640x480 30 fps one, a 160x120 folder of frames;
    its table says what each is tracked at, and so does the one line ``track`` logs."""
    picked = choose(native, fps, video)
    assert (picked.resolution, picked.stride) == (size, stride)
    kind = f"{native[0]}x{native[1]} " + (f"{fps:g} fps video" if video else "folder of frames")
    every = "every frame" if stride == 1 else f"every {stride}th frame"
    row = f"| {kind} | {size[0]}x{size[1]}, {every} |"
    assert row in README.read_text(), row
    assert picked.line().startswith(f"tracking {size[0]}x{size[1]}, {every}")
    # an option stands over its automatic choice
    assert choose(native, fps, video, stride=2, resolution="80x60").resolution == (80, 60)
    assert choose(native, fps, video, stride=2, resolution="native").stride == 2


def test_track_and_info_say_what_they_chose_and_run_json_keeps_it(tmp_path, caplog):
    """A 60 fps video at 192x108 with no options: every 10th frame at 160x90, said in one line and recorded in
    run.json; `--stride` and `--resolution` still decide. A clip too short for that stride keeps 12 frames."""
    import logging

    from rrto_slam.cli import main

    seq = tmp_path / "seq"
    write_sequence(seq, frames=12, width=192, height=108, seed=2, speed=10)
    video = held_video(seq, tmp_path / "video.mp4", 60.0, hold=10)  # 120 frames, 12 of them new
    caplog.set_level(logging.INFO, logger="rrto_slam")
    run = tmp_path / "run"
    assert main(["track", str(video), "--out", str(run), "--no-progress", "--variant", "photometric", *FAST]) == 0
    assert "tracking 160x90, every 10th frame (the input is 192x108" in caplog.text
    doc = json.loads((run / "run.json").read_text())
    assert doc["source"]["stride"] == 10 and doc["source"]["resolution"] == [160, 90] and doc["frames_tracked"] == 12
    assert doc["source"]["choices"]["stride"] == 10 and len(doc["source"]["choices"]["reasons"]) == 2
    own = tmp_path / "own"
    assert main(["track", str(video), "--out", str(own), "--no-progress", "--variant", "photometric", *FAST,
                 "--stride", "6", "--resolution", "80x45", "--max-frames", "4"]) == 0
    doc = json.loads((own / "run.json").read_text())
    assert (doc["source"]["stride"], doc["source"]["resolution"], doc["source"].get("choices")) == (6, [80, 45], None)
    short = choose((192, 108), 60.0, True, frames=60)
    assert short.stride == 5 and short.reasons[1] == "a short 60 fps video (60 frames): at least 12 tracked"


def test_info_prints_the_choices_track_makes(tmp_path, capsys):
    from rrto_slam.cli import main

    seq = tmp_path / "seq"
    write_sequence(seq, frames=2, width=200, height=150, seed=1)
    video = held_video(seq, tmp_path / "video.mp4", 30.0, hold=30)  # 60 frames
    assert main(["info", str(video)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["stride"], out["resolution"], out["frames"]) == (5, [160, 120], 12)
    assert out["choices"]["reasons"][1] == "a 30 fps video: about 6 tracked frames per second"
    assert out["camera"] == {"from": "given"}  # the generator's video.intrinsics.txt, found beside the video
    assert main(["info", str(video), "--stride", "1", "--resolution", "native"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["stride"], out["resolution"], out["choices"]) == (1, [200, 150], None)


@pytest.mark.parametrize("fov", [40.0, 90.0])
def test_the_first_frames_give_the_focal_length(tmp_path, fov):
    """The focal length that makes the first pairs' fundamental matrices essential, at a narrow and a wide lens:
    within 4 % before any bundle adjustment (0.9 % and 1.0 % when measured)."""
    from rrto_slam.data import open_source
    from rrto_slam.self_calibration import estimate_focal

    seq = tmp_path / "seq"
    meta = write_sequence(seq, frames=6, width=320, height=240, seed=0, fov_deg=fov, speed=5)  # every 5th of 30
    src = open_source(seq)
    est = estimate_focal([src[k].rgb for k in range(len(src))])
    assert est is not None and est.pairs >= 10
    assert est.focal == pytest.approx(meta["intrinsics"][0], rel=0.04)
    assert est.fov_deg == pytest.approx(fov, rel=0.04)


def test_a_video_without_intrinsics_is_self_calibrated(tmp_path, caplog):
    """`track video.mp4` with its intrinsics file hidden: the focal length is estimated from the first frames
    (said in the log, recorded in run.json), then refined by the bundle adjustment to the true one within 3 %."""
    from rrto_slam.cli import main

    seq = tmp_path / "seq"
    # every 3rd frame of a 40-frame path, at 6 fps: tracked frame by frame (the 14 a 30 fps render would give)
    meta = write_sequence(seq, frames=14, width=320, height=240, seed=0, fov_deg=70.0, speed=3, fps=6.0)
    bare = tmp_path / "bare.mp4"
    shutil.copy(seq / "video.mp4", bare)  # without video.intrinsics.txt beside it
    run = tmp_path / "run"
    # fewer tracker iterations than the monocular preset's (the bundle adjustment decides the focal length)
    assert main(["track", str(bare), "--out", str(run), "--no-progress", "--set", "local.max_iters=3",
                 "--set", "mapping.replay_iters=1"]) == 0
    assert re.search(r"the focal length estimated from the first frames: [\d.]+ px at 160x120", caplog.text)
    assert "guessing a 79 degree" not in caplog.text
    doc = json.loads((run / "run.json").read_text())
    true = meta["intrinsics"][0]  # at 320x240, the size the bundle's features are found at
    assert doc["source"]["camera"]["from"] == "self-calibration" and doc["source"]["intrinsics_guessed"]
    assert doc["source"]["camera"]["focal_px"] == pytest.approx(true, rel=0.05)
    assert doc["bundle"]["applied"] and doc["bundle"]["intrinsics"] == "focal"
    assert doc["bundle"]["camera"]["fx"] == pytest.approx(true, rel=0.03)


def test_a_camera_that_does_not_move_falls_back_on_the_guess(tmp_path, caplog):
    """No parallax, no fundamental matrix: the field-of-view guess, said as before."""
    import numpy as np

    from rrto_slam.api import open_input
    from rrto_slam.self_calibration import estimate_focal

    seq = tmp_path / "seq"
    write_sequence(seq, frames=12, width=160, height=120, seed=0, fov_deg=60.0)
    from rrto_slam.data import open_source

    still = [open_source(seq)[0].rgb] * 6
    assert estimate_focal(still) is None
    flat = tmp_path / "flat"
    flat.mkdir()
    import cv2

    for k in range(6):
        cv2.imwrite(str(flat / f"{k:03d}.png"), np.full((120, 160, 3), 128, np.uint8))
    src = open_input(flat)
    assert src.intrinsics_guessed and src.camera_note == {"from": "guess", "fov_deg": 79.0}
    assert "guessing a 79 degree horizontal field of view" in caplog.text


def test_the_eta_leaves_the_first_frame_out(monkeypatch):
    """The first frame costs ten later ones (the kernels compile, the first models are built): the bar's rate, and
    so its ETA, is the mean over the frames after it, exact here after 10 frames where counting the first would
    put it 90 % off."""
    from rrto_slam.progress import progress_bar

    clock = [0.0]
    bar = progress_bar(100, True)
    bar._time = lambda: clock[0]
    bar.start_t = bar.last_print_t = 0.0
    for k in range(10):
        clock[0] += 10.0 if k == 0 else 1.0
        bar.update(1)
    d = bar.format_dict
    rate = (d["n"] - d["initial"]) / d["elapsed"]
    bar.close()
    assert (d["total"] - d["n"]) / rate == pytest.approx(90.0)  # 90 frames left at 1 s each
    assert d["eta"] == "01:30"


def test_the_eta_adds_the_bundle_adjustments_estimate(tmp_path, monkeypatch):
    """The bar's ETA is the frames' remaining time plus what the stage after them is estimated to take; in a
    monocular run, the bundle adjustment's estimate grows with the keyframe features' detection time."""
    import rrto_slam.pipeline as pipeline
    from rrto_slam.progress import progress_bar

    clock = [0.0]
    bar = progress_bar(100, True, after=lambda: 30.0)
    bar._time = lambda: clock[0]
    bar.start_t = bar.last_print_t = 0.0
    for k in range(10):
        clock[0] += 10.0 if k == 0 else 1.0
        bar.update(1)
    assert bar.format_dict["eta"] == "02:00"  # 90 s of frames, 30 s after them
    bar.close()
    # a run: the estimate the bar is given is the features' seconds per tracked frame, times the frames, times the
    # stage's measured ratio
    seen = []
    real = pipeline.progress_bar
    monkeypatch.setattr(pipeline, "progress_bar", lambda *a, after=None, **k: seen.append(after) or real(*a, **k))
    seq = tmp_path / "seq"
    write_sequence(seq, frames=4, width=64, height=48, seed=0)
    from rrto_slam.api import track

    res = track(seq / "video.mp4", tmp_path / "run", progress=False, overrides=["local.max_iters=3"])
    after = seen[0]
    assert after is not None  # a video tracked by rrto-graph ends with the bundle adjustment
    features = res.summary["stage_seconds"]["features"]
    assert features > 0 and after() == pytest.approx(pipeline.BUNDLE_PER_FEATURE_SECOND * features / 4 * 4)


def test_a_monocular_run_with_the_bundle_stage_takes_the_monocular_preset(tmp_path):
    """No --config: a video tracked by rrto-graph (which ends with the bundle adjustment) takes the monocular
    preset's tracker iterations; the paper's variants (no bundle stage), an RGB-D input and a given --config keep
    what they name."""
    from rrto_slam.api import config_for, open_input
    from rrto_slam.config import load_config

    seq = tmp_path / "seq"
    write_sequence(seq, frames=4, width=64, height=48, seed=0)
    video, rgbd = open_input(seq / "video.mp4"), open_input(seq)
    fast, default = load_config("fast"), load_config("default")
    mono = config_for(video)
    assert mono.tracking.gn_iters == fast.tracking.gn_iters != default.tracking.gn_iters
    assert any("monocular preset" in r for r in video.choices.reasons)
    assert config_for(open_input(seq / "video.mp4"), variant="photometric").tracking.gn_iters == \
        default.tracking.gn_iters
    assert config_for(rgbd).tracking.gn_iters == default.tracking.gn_iters
    assert config_for(open_input(seq / "video.mp4"), "default").tracking.gn_iters == default.tracking.gn_iters
