import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rrto_slam.geometry import se3_exp
from rrto_slam.optimization.reliability import cycle_confidence, motion_prior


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


def test_unknown_backward_start_is_an_input_error():
    from rrto_slam.config import load_config
    from rrto_slam.errors import InputError

    with pytest.raises(InputError, match="backward_init"):
        load_config("default", ["reliability.backward_init=forward"])
