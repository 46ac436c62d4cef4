import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rrto_slam.backend.reliability import cycle_confidence, motion_prior, normaliser_floor
from rrto_slam.geometry import se3_exp


def pose(omega=(0, 0, 0), v=(0, 0, 0)):
    return se3_exp(torch.tensor([*omega, *v], dtype=torch.float64)).numpy()


def test_exact_inverse_pair_has_full_confidence():
    fwd = pose((0.02, -0.01, 0.03), (0.05, 0.0, -0.02))
    r = cycle_confidence(fwd, np.linalg.inv(fwd))
    assert r.c == pytest.approx(1.0, abs=1e-12) and r.e_t < 1e-12 and r.e_r < 1e-6


def test_pure_rotation_uses_the_eps_floor():
    fwd = pose((0.0, 0.05, 0.0))  # no translation: the normaliser is eps
    bwd = np.linalg.inv(fwd)
    bwd[:3, 3] += [2e-4, 0.0, 0.0]
    r = cycle_confidence(fwd, bwd)
    assert r.e_t == pytest.approx(2e-4) and r.e_t_norm == pytest.approx(2e-4 / 1e-3)
    assert r.c == pytest.approx(math.exp(-0.5 * 0.2), rel=1e-6)


def test_the_floor_is_a_pixel_of_translation_at_the_median_depth():
    assert normaliser_floor(1e-3, 1.0, 1.5, 150.0) == pytest.approx(0.01)
    assert normaliser_floor(1e-3, 2.0, 1.5, 150.0) == pytest.approx(0.02)
    assert normaliser_floor(1e-3, 0.0, 1.5, 150.0) == 1e-3  # the paper's eps alone
    assert normaliser_floor(1e-3, 1.0, 0.01, 150.0) == 1e-3  # never below it


def test_on_a_turn_in_place_the_floor_keeps_c_falling_with_the_error():
    """A camera that only turns: every millimetre of tracked translation is error. Transition B's solves put 5 mm
    of translation in (its backward solve 2 mm off closing the cycle), A's 1 mm (1 mm off): B is the worse. Divided
    by the tracked translation alone, B's cycle error looks the smaller (0.4 of its step against 1) and B gets the
    higher c; with the floor at a pixel's worth of translation (1 cm at 1.5 m and 150 px) B's is the lower."""
    turn = (0.0, math.radians(3.0), 0.0)

    def transition(t_fwd, e_t, eps):
        fwd = pose(turn, (t_fwd, 0.0, 0.0))
        err = np.eye(4)
        err[:3, 3] = (e_t, 0.0, 0.0)
        return cycle_confidence(fwd, err @ np.linalg.inv(fwd), eps=eps).c

    paper = {"A": transition(1e-3, 1e-3, 1e-3), "B": transition(5e-3, 2e-3, 1e-3)}
    floor = normaliser_floor(1e-3, 1.0, 1.5, 150.0)
    floored = {"A": transition(1e-3, 1e-3, floor), "B": transition(5e-3, 2e-3, floor)}
    assert paper["B"] > paper["A"]
    assert floored["B"] < floored["A"]


def test_known_residuals_give_the_closed_form():
    fwd = pose(v=(0.1, 0.0, 0.0))
    err = pose(omega=(0.0, 0.0, math.radians(2.0)))
    err[:3, 3] = (0.0, 0.01, 0.0)
    bwd = err @ np.linalg.inv(fwd)  # so that C = bwd @ fwd = err
    r = cycle_confidence(fwd, bwd)
    assert r.e_t == pytest.approx(0.01) and r.e_r == pytest.approx(math.radians(2.0))
    assert r.c == pytest.approx(math.exp(-0.5 * (0.01 / 0.1 + 2.0 / 5.0)), rel=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.floats(0, 0.2), st.floats(0, 0.3), st.floats(0.001, 0.5))
def test_confidence_is_bounded_and_monotone(t_err, r_err, motion):
    fwd = pose(v=(motion, 0, 0))
    small = cycle_confidence(fwd, pose((r_err, 0, 0), (0, t_err, 0)) @ np.linalg.inv(fwd))
    big = cycle_confidence(fwd, pose((r_err * 1.5 + 1e-3, 0, 0), (0, t_err * 1.5 + 1e-4, 0)) @ np.linalg.inv(fwd))
    assert 0 < big.c <= small.c <= 1


def test_gated_warm_start():
    prev = pose(v=(0.03, 0, 0))
    init, used = motion_prior(prev, 0.9)
    assert used and np.allclose(init, prev)
    init, used = motion_prior(prev, 0.5)
    assert not used and np.allclose(init, np.eye(4))
    init, used = motion_prior(prev, 0.5, gated=False)
    assert used and np.allclose(init, prev)
    assert motion_prior(None, None)[1] is False


@pytest.mark.parametrize("start", ["identity", "inverse_init"])
def test_backward_solve_start(synth_smooth, start):
    """The backward solve starts from identity or from the inverse of the forward solve's warm start, never from the
    forward result. Smooth motion: some forward solves are warm-started, so the two starts differ there."""
    import rrto_slam.pipeline as pipeline
    from rrto_slam.config import load_config
    from rrto_slam.data import open_source
    from rrto_slam.geometry import invert
    from rrto_slam.tracking import track_pose

    calls = {"forward": [], "backward": []}

    def recording(direction):
        def solve(model, cam, rgb, depth, init, *args, **kwargs):
            res = track_pose(model, cam, rgb, depth, init, *args, **kwargs)
            calls[direction].append((init.clone(), res.delta.clone()))
            return res
        return solve

    cfg = load_config("fast", [f"reliability.backward_init={start}"], variant="rrto")
    res = pipeline.track_sequence(open_source(synth_smooth, max_frames=6), cfg, None, progress=False,
                                  forward_solver=recording("forward"), backward_solver=recording("backward"))
    assert "prior" in [r["gate"] for r in res.rows[1:]]
    assert not any(r["retried"] for r in res.rows[1:])
    assert len(calls["forward"]) == len(calls["backward"]) == 5  # one of each per transition
    for (f_init, f_delta), (b_init, _) in zip(calls["forward"], calls["backward"]):
        want = torch.eye(4, dtype=torch.float64) if start == "identity" else invert(f_init)
        assert torch.equal(b_init, want)
        assert not torch.allclose(b_init, invert(f_delta), atol=1e-6)


@pytest.mark.parametrize("tol", [None, 0.2])
def test_backward_solve_stops_at_its_own_tolerance(synth_smooth, tol):
    """``reliability.backward_tol_px`` is the backward solve's stop in place of ``tracking.tol_px``; the forward solve
    keeps the tracker's. Unset, both stop where the tracker does."""
    import rrto_slam.pipeline as pipeline
    from rrto_slam.config import load_config
    from rrto_slam.data import open_source
    from rrto_slam.tracking import track_pose

    seen = {"forward": [], "backward": []}

    def recording(direction):
        def solve(model, cam, rgb, depth, init, cfg, *args, **kwargs):
            seen[direction].append(cfg.tol_px)
            return track_pose(model, cam, rgb, depth, init, cfg, *args, **kwargs)
        return solve

    cfg = load_config("fast", [f"reliability.backward_tol_px={'null' if tol is None else tol}"], variant="rrto")
    pipeline.track_sequence(open_source(synth_smooth, max_frames=4), cfg, None, progress=False,
                            forward_solver=recording("forward"), backward_solver=recording("backward"))
    assert seen["forward"] == [0.05] * 3
    assert seen["backward"] == [0.05 if tol is None else tol] * 3


def test_unknown_backward_start_is_an_input_error():
    from rrto_slam.config import load_config
    from rrto_slam.errors import InputError

    with pytest.raises(InputError, match="backward_init"):
        load_config("default", ["reliability.backward_init=forward"])


def test_the_pipeline_floors_the_normaliser_at_the_local_models_median_depth(synth_smooth, monkeypatch):
    """With the feature start (rrto-graph), c_k is computed with the floor of ``reliability.eps_px`` pixels at frame
    k's local model's median depth; the paper's variants (rrto) keep its eps."""
    import rrto_slam.backend.rrto as backend
    import rrto_slam.pipeline as pipeline
    from rrto_slam.config import load_config
    from rrto_slam.data import open_source

    seen = []

    def recording(fwd, bwd, theta0_deg, eps):
        seen.append(eps)
        return cycle_confidence(fwd, bwd, theta0_deg, eps)

    monkeypatch.setattr(backend, "cycle_confidence", recording)
    medians = []
    real_set_local = pipeline.Tracker._set_local

    def set_local(self, local, rec):
        medians.append(local.median_depth)
        real_set_local(self, local, rec)

    monkeypatch.setattr(pipeline.Tracker, "_set_local", set_local)
    src = open_source(synth_smooth, max_frames=4)
    focal = 0.5 * (src.intrinsics.fx + src.intrinsics.fy)
    for variant, eps_px in (("rrto-graph", 1.0), ("rrto-graph", 3.0), ("rrto", 1.0)):
        seen.clear()
        medians.clear()
        cfg = load_config("fast", [f"reliability.eps_px={eps_px}"], variant=variant)
        pipeline.track_sequence(src, cfg, None, progress=False)
        assert len(seen) == 3
        if variant == "rrto":
            assert seen == [1e-3] * 3
        else:
            assert all(e > 1e-3 for e in seen)
            assert seen == pytest.approx([eps_px * m / focal for m in medians[1:]], rel=1e-12)
