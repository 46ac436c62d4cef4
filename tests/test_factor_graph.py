import numpy as np
import torch
from conftest import chain, relative
from hypothesis import given, settings
from hypothesis import strategies as st

from rrto_slam.backend.factor_graph import PoseSmoother
from rrto_slam.geometry import se3_exp, se3_log


def transition_error(est, poses, k):
    e = np.linalg.inv(relative(poses[k - 1], poses[k])) @ relative(est[k - 1], est[k])
    return float(torch.linalg.norm(se3_log(torch.from_numpy(e))))


def solve_chain(poses, corrupt_k, conf_of_corrupt):
    sm = PoseSmoother(lag=20.0, insert_threshold=0.01)
    sm.add_first(0, poses[0])
    bad = se3_exp(torch.tensor([0.1, 0.0, 0.0, 0.2, 0.0, 0.0], dtype=torch.float64)).numpy()
    est = {0: poses[0]}
    for k in range(1, len(poses)):
        d = relative(poses[k - 1], poses[k])
        c = 1.0
        if k == corrupt_k:
            d, c = bad @ d, conf_of_corrupt
        sm.add_transition(k - 1, k, d, c, d @ est[k - 1])
        est[k] = d @ est[k - 1]
        if k >= 2:  # skip connections (as the window refinement gives): exact, moderately certain
            sm.add_relative(k - 2, k, relative(poses[k - 2], poses[k]), [0.02] * 3 + [0.04] * 3)
    return sm.solve(), sm


def test_low_confidence_measurement_is_overruled():
    poses = chain(10)
    weighted, _ = solve_chain(poses, 5, 0.02)
    uniform, _ = solve_chain(poses, 5, 1.0)
    assert transition_error(weighted, poses, 5) < 0.3 * transition_error(uniform, poses, 5)


def test_poses_older_than_the_lag_leave_the_estimate():
    poses = chain(12)
    sm = PoseSmoother(lag=4.0)
    sm.add_first(0, poses[0])
    for k in range(1, 12):
        d = relative(poses[k - 1], poses[k])
        sm.add_transition(k - 1, k, d, 1.0, poses[k])
        est = sm.solve()
    assert min(est) >= 11 - 4 - 1 and max(est) == 11
    assert np.allclose(est[11], poses[11], atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=15))
def test_no_sequence_of_confidences_leaves_a_pose_unconstrained(confs):
    poses = chain(len(confs) + 1, seed=3)
    sm = PoseSmoother(lag=5.0, insert_threshold=0.5)
    sm.add_first(0, poses[0])
    for k, c in enumerate(confs, start=1):
        sm.add_transition(k - 1, k, relative(poses[k - 1], poses[k]), max(c, 1e-3), poses[k])
        est = sm.solve()  # would raise IndeterminantLinearSystem for an unconstrained pose
        assert k in est
    assert sm.weak_factors == sum(c < 0.5 for c in confs)
    assert sm.between_factors + sm.weak_factors == len(confs)


def test_window_factors_replace_the_previous_refinement():
    """Refinement results re-measured every round enter once: the smoother's factor count does not grow with
    the number of rounds, and the solution follows the latest refinement."""
    poses = chain(6)
    sm = PoseSmoother(lag=10.0)
    sm.add_first(0, poses[0])
    for k in range(1, 6):
        sm.add_transition(k - 1, k, relative(poses[k - 1], poses[k]), 0.9, poses[k])
    sm.solve()
    base = sm.size
    shifted = {i: p for i, p in enumerate(poses)}
    shifted[5] = se3_exp(torch.tensor([0, 0, 0, 0.05, 0, 0], dtype=torch.float64)).numpy() @ poses[5]
    sizes = []
    for _ in range(3):
        sm.set_window(1, {i: poses[i] for i in range(1, 6)}, [0.01] * 6)
        sm.solve()
        sizes.append(sm.size)
    assert sizes == [base + 4] * 3
    sm.set_window(1, {i: shifted[i] for i in range(1, 6)}, [1e-4] * 6)  # a tight, different refinement wins
    est = sm.solve()
    assert sm.size == base + 4
    assert np.allclose(est[5], shifted[5], atol=1e-3)
