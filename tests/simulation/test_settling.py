"""Settling lag of the visible shape, in simulated time."""

import numpy as np
import pytest

from simulation.settling import Settling


def _shapes():
    a = np.zeros((5, 3))
    b = a.copy()
    b[:, 2] = 0.04
    return a, b


def test_first_order_lag():
    a, b = _shapes()
    s = Settling(a, tau_s=3.0)
    s.set_target(b)
    s.step(3.0)
    np.testing.assert_allclose(s.visible_m[:, 2], 0.04 * (1 - np.exp(-1)))
    assert not s.settled()
    s.step(3.0 * 10)
    assert s.settled()


def test_time_scale_runs_faster_and_step_size_does_not_matter():
    a, b = _shapes()
    fast, fine = Settling(a, tau_s=3.0, time_scale=10.0), Settling(a, tau_s=3.0, time_scale=10.0)
    fast.set_target(b)
    fine.set_target(b)
    fast.step(0.3)
    for _ in range(30):
        fine.step(0.01)
    np.testing.assert_allclose(fast.visible_m, fine.visible_m)
    np.testing.assert_allclose(fast.visible_m[0, 2], 0.04 * (1 - np.exp(-1)))


def test_settles_within_predicted_time_with_injected_clock():
    a, b = _shapes()
    s = Settling(a, tau_s=2.0, time_scale=4.0, tol_m=1e-4)
    s.advance_to(100.0)
    s.set_target(b)
    t_need = s.time_to_settle_s(0.04)
    s.advance_to(100.0 + 0.98 * t_need)
    assert not s.settled()
    s.advance_to(100.0 + 1.02 * t_need)
    assert s.settled()
    with pytest.raises(ValueError):
        s.advance_to(50.0)


def test_hysteresis_leaves_play_and_depends_on_direction():
    a, b = _shapes()
    s = Settling(a, tau_s=0.0, hysteresis_m=0.002)
    s.set_target(b)
    s.step(0.1)
    assert s.visible_m[0, 2] == pytest.approx(0.038)
    s.set_target(a)
    s.step(0.1)
    assert s.visible_m[0, 2] == pytest.approx(0.002)  # coming down it stops on the other side
    assert s.settled()


def test_zero_tau_follows_at_once():
    a, b = _shapes()
    s = Settling(a, tau_s=0.0)
    s.set_target(b)
    np.testing.assert_allclose(s.step(0.0), b)
