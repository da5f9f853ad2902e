"""Every start counts: diverged starts enter the RMSE at the documented cap and are not stabilised."""

import numpy as np

import contractlearn  # noqa: F401
from contractlearn.evaluation import Criterion, Trajectories, evaluate_trajectories
from contractlearn.systems import Box


def test_diverged_starts_are_capped_counted_and_never_stabilised():
    box = Box(-np.ones(2), np.ones(2))  # X = [-1, 1]^2; widened by one half-width: [-2, 2]^2
    t = np.arange(21)
    converging = np.stack([0.5 * 0.7**t, 0.0 * t], -1)
    to_nan = converging.copy()
    to_nan[5:] = np.nan
    # leaves the widened box at step 3 (x = 2.5) and comes back to x_r: diverged for good all the same
    out_and_back = converging.copy()
    out_and_back[3] = [2.5, 0.0]
    traj = Trajectories(np.stack([converging, to_nan, out_and_back]), np.zeros((3, 20, 1)))
    ev = evaluate_trajectories(traj, np.zeros(2), (0,), Criterion(converged_window=5), box)
    cap = np.linalg.norm([4.0, 4.0])  # the diameter of [-2, 2]^2
    np.testing.assert_array_equal(ev.diverged, [False, True, True])
    np.testing.assert_array_equal(ev.stabilized, [True, False, False])
    want_nan = np.sqrt(np.mean(np.r_[0.5 * 0.7 ** t[:5], np.full(16, cap)] ** 2))
    want_out = np.sqrt(np.mean(np.r_[0.5 * 0.7 ** t[:3], np.full(18, cap)] ** 2))
    np.testing.assert_allclose(ev.rmse, [np.sqrt(np.mean((0.5 * 0.7**t) ** 2)), want_nan, want_out], rtol=1e-12)
    np.testing.assert_allclose(ev.position_error[1, 5:], 4.0)  # the position cap: the widened box's x-width
    s = ev.summary()
    assert s["diverged_fraction"] == 2 / 3 and s["stabilized_fraction"] == 1 / 3
    np.testing.assert_allclose(s["rmse_mean"], np.mean(ev.rmse), rtol=1e-12)  # no start dropped


def test_a_start_inside_the_widened_box_has_not_diverged():
    box = Box(-np.ones(1), np.ones(1))
    states = np.array([[[1.9], [1.0], [0.0]]])  # outside X, inside X widened by one half-width
    ev = evaluate_trajectories(Trajectories(states, np.zeros((1, 2, 1))), np.zeros(1),
                               criterion=Criterion(converged_window=1), state_box=box)
    assert not ev.diverged[0] and ev.stabilized[0]
