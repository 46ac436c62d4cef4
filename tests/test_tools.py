"""The scripts in tools/ that the README's figures depend on."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def test_frames_to_video_writes_the_colour_frames_only(tmp_path, synth_smooth):
    from rrto_slam.data import open_source

    out = tmp_path / "seq.mp4"
    res = subprocess.run([sys.executable, str(ROOT / "tools" / "frames_to_video.py"), str(synth_smooth), str(out),
                          "--first", "2", "--last", "9"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    meta = json.loads(res.stdout.strip().splitlines()[-1])
    assert meta["frames"] == 8 and meta["size"] == [80, 60]
    video = open_source(out)
    assert len(video) == 8 and not video.has_depth and not video.has_poses
    frames = open_source(synth_smooth)
    diff = np.abs(video[0].rgb - frames[2].rgb).mean()  # frame 2 of the folder is the video's first (mp4v loss)
    assert diff < 0.03 and diff < np.abs(video[0].rgb - frames[6].rgb).mean()
