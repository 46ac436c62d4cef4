"""The variants of DESIGN section 2 end to end on tiny synthetic sequences: what each computes and records."""

import json

import numpy as np
import pytest

from rrto_slam.backend.rrto import settle_pixels
from rrto_slam.camera import Intrinsics
from rrto_slam.config import load_config
from rrto_slam.data import open_source
from rrto_slam.evaluation import transition_errors
from rrto_slam.pipeline import FRAME_COLUMNS, read_frames_csv, track_sequence
from rrto_slam.synthetic import write_sequence
from rrto_slam.variants import VARIANTS


@pytest.mark.parametrize("name", list(VARIANTS))
def test_every_variant_runs_and_records_what_it_computes(synth_smooth, tmp_path, name):
    v = VARIANTS[name]
    src = open_source(synth_smooth, max_frames=4)
    result = track_sequence(src, load_config("fast", variant=name), tmp_path, progress=False)
    rows = read_frames_csv(tmp_path / "frames.csv")
    assert list(rows[0]) == FRAME_COLUMNS and len(rows) == 4
    later = rows[1:]
    assert all((r["c"] != "") == v.needs_confidence for r in later)
    assert all((r["window_rounds"] != "") == v.window for r in later)
    assert all((r["factor"] != "") == v.graph for r in later)
    if v.needs_confidence:
        assert all(0.0 < float(r["c"]) <= 1.0 for r in later)
        assert all(float(r["e_r_deg"]) >= 0 and float(r["e_t"]) >= 0 for r in later)
    if not v.motion_prior:
        assert all(r["gate"] == "identity" for r in later)
    meta = json.loads((tmp_path / "run.json").read_text())
    counts = meta["transitions"]
    assert meta["variant"] == name and meta["status"] == "complete"
    if v.graph:
        assert counts["between_factors"] + counts["weak_factors"] == 3
        assert counts["between_factors"] == sum(r["factor"] == "between" for r in later)
    if v.motion_prior:
        assert counts["warm_started"] + counts["fell_back"] == 2  # frames 2 and 3 have a previous transition
    assert counts["window_refinements"] == (3 if v.window else 0)
    # the tiny sequence is tracked by every variant
    assert result.summary["ate_percent_of_path"] < 5.0, (name, result.summary)


def _jolts(src):
    """Frames whose camera centre did not move (the generator's jolts)."""
    centres = np.stack([src[i].pose_c2w[:3, 3] for i in range(len(src))])
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    return [k + 1 for k in np.flatnonzero(steps < 1e-9)]


@pytest.fixture(scope="module")
def gated_runs(tmp_path_factory):
    runs = {}
    for motion in ("jerky", "smooth"):
        data = tmp_path_factory.mktemp(motion)
        write_sequence(data, frames=16, width=80, height=60, seed=3, motion=motion, video=False)
        src = open_source(data)
        res = track_sequence(src, load_config("fast", variant="mp-gated"), None, progress=False)
        runs[motion] = (src, res)
    return runs


def test_gate_falls_back_after_the_jolts_of_a_jerky_sequence(gated_runs):
    src, res = gated_runs["jerky"]
    jolts = [j for j in _jolts(src) if j + 1 < len(src)]
    assert len(jolts) >= 2
    tau = load_config("fast").reliability.tau_c
    for j in jolts:
        # the jolt itself is an unreliable transition, so the next frame starts from identity
        assert res.rows[j]["c"] < tau, (j, res.rows[j]["c"])
        assert res.rows[j + 1]["gate"] == "fallback", j
    assert res.summary["transitions"]["fell_back"] >= len(jolts)


def test_gate_warms_up_on_a_smooth_sequence(gated_runs):
    src, res = gated_runs["smooth"]
    counts = res.summary["transitions"]
    assert counts["warm_started"] >= len(src) - 3 and counts["fell_back"] <= 1, counts
    tau = load_config("fast").reliability.tau_c
    for prev, row in zip(res.rows[1:], res.rows[2:]):  # the gate reads the previous transition's c
        assert row["gate"] == ("prior" if prev["c"] >= tau else "fallback")


def test_ungated_prior_never_falls_back(synth_smooth):
    src = open_source(synth_smooth, max_frames=5)
    res = track_sequence(src, load_config("fast", variant="mp-ungated"), None, progress=False)
    assert [r["gate"] for r in res.rows[1:]] == ["identity", "prior", "prior", "prior"]
    assert res.summary["transitions"]["fell_back"] == 0


def test_gaze_search_tracks_the_jolts_of_a_jerky_sequence(gated_runs):
    """The jolts turn the gaze 4-8 degrees in one frame: with the default gaze search the jolt transitions are
    tracked to the reference, without it (the same run, ``tracking.start_search_deg=[]``) they are not."""
    src, searched = gated_runs["jerky"]
    plain = track_sequence(src, load_config("fast", ["tracking.start_search_deg=[]"], variant="mp-gated"), None,
                           progress=False)
    ref = np.stack([src[i].pose_c2w for i in range(len(src))])
    jolts = _jolts(src)
    for res, bound in ((searched, 0.5), (plain, None)):
        _, rot_err = transition_errors(res.deltas, ref)
        errs = [rot_err[j - 1] for j in jolts]
        if bound is None:
            assert max(errs) > 2.0, errs  # the premise: without the search some jolt is lost
        else:
            assert max(errs) < bound, errs
    assert searched.summary["ate_percent_of_path"] < 0.5 * plain.summary["ate_percent_of_path"]
    turned = [j for j, r in enumerate(searched.rows) if r.get("turned_start_deg", 0) > 0]
    assert set(turned) & set(jolts) and searched.summary["transitions"]["turned_starts"] == len(turned)
    assert plain.summary["transitions"]["turned_starts"] == 0


def test_window_rounds_stop_once_the_factor_solve_settles(synth_smooth, tmp_path):
    """``graph.rounds`` is a cap: a second photometric round runs only where the factor solve moved a window pose by
    ``graph.settle_px`` pixels or more (frames.csv ``graph_px``, and ``graph_px_last`` after the last round); with
    ``settle_px: 0`` every round runs."""
    src = open_source(synth_smooth, max_frames=6)
    rows = {}
    for settle in (0.0, 0.005, 1e6):
        track_sequence(src, load_config("fast", [f"graph.settle_px={settle}"], variant="rrto-graph"),
                       tmp_path / str(settle), progress=False)
        rows[settle] = read_frames_csv(tmp_path / str(settle) / "frames.csv")[1:]
    assert [int(r["window_rounds"]) for r in rows[0.0]] == [2] * 5
    assert all(float(r["graph_px_last"]) > 0 for r in rows[0.0])
    assert [int(r["window_rounds"]) for r in rows[1e6]] == [1] * 5
    assert all(r["graph_px_last"] == "" for r in rows[1e6])
    mid = rows[0.005]
    assert [int(r["window_rounds"]) for r in mid] == [1 if float(r["graph_px"]) < 0.005 else 2 for r in mid]
    assert {int(r["window_rounds"]) for r in mid} == {1, 2}  # the threshold splits this sequence's windows


def test_settle_threshold_keeps_its_angle_of_view_at_finer_resolutions():
    """``graph.settle_px`` counts pixels of a ``tracking.tol_px_width``-wide image, as the tracker's stop does; unset,
    the alternation settles at ``tracking.tol_px`` pixels of the image tracked."""
    cam = Intrinsics(132.5, 132.5, 79.625, 59.625, 160, 120)
    cfg = load_config("default")
    assert settle_pixels(cfg, cam) == pytest.approx(0.2)
    assert settle_pixels(cfg, cam.scaled(640, 480)) == pytest.approx(0.8)
    assert settle_pixels(load_config("default", ["graph.settle_px=null"]), cam.scaled(640, 480)) == 0.05
    assert settle_pixels(load_config("default", ["tracking.tol_px_width=0"]), cam.scaled(640, 480)) == 0.2
