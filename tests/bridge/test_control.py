"""Pure control and safety logic in simulated time: PID, calibration, settled detector, supervisor."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_bridge.control import Calibration, PidBank, SettledDetector
from firmware_bridge.safety import Supervisor
from shared.config import ControlConfig, PidGains, load_rig


def _bank(kp=0.5, ki=0.1, kd=0.0, k=2, **ctl):
    return PidBank([PidGains(kp=kp, ki=ki, kd=kd)] * k, ControlConfig(**ctl))


def test_pid_output_is_limited_and_integral_does_not_wind_up():
    pid = _bank(kp=1.0, ki=1.0, output_limit=0.8, integral_limit=0.5)
    pid.reset([0.0, 0.0])
    for _ in range(100):  # 10 s of a huge error: saturated all along
        u = pid.update([50.0, -50.0], [0.0, 0.0], 0.1)
    np.testing.assert_allclose(u, [0.8, -0.8])
    np.testing.assert_allclose(pid.integral, [0.0, 0.0])  # conditional integration held it
    u = pid.update([0.0, 0.0], [0.0, 0.0], 0.1)  # error gone: output falls at once (no stored windup)
    np.testing.assert_allclose(u, [0.0, 0.0])


def test_pid_integral_is_clamped():
    pid = _bank(kp=0.0, ki=1.0, integral_limit=0.3)
    pid.reset([0.0, 0.0])
    for _ in range(50):
        u = pid.update([1.0, 1.0], [0.0, 0.0], 0.1)
    np.testing.assert_allclose(u, [0.3, 0.3])


def test_bumpless_start_and_no_derivative_kick_on_setpoint_change():
    pid = _bank(kp=0.0, ki=0.0, kd=1.0, derivative_filter_s=0.0)
    pid.reset([5.0, 5.0])
    u = pid.update([20.0, 0.0], [5.0, 5.0], 0.01)  # setpoint jump, measurement unchanged
    np.testing.assert_allclose(u, [0.0, 0.0])
    u = pid.update([20.0, 0.0], [5.1, 5.0], 0.01)  # measurement rising: derivative brakes
    assert u[0] < 0 and u[1] == 0


def test_pid_refuses_non_finite_input_and_keeps_its_state():
    pid = _bank()
    pid.reset([0.0, 0.0])
    pid.update([1.0, 1.0], [0.0, 0.0], 0.1)
    before = pid.integral.copy()
    for sp, y, dt in (([np.nan, 1], [0, 0], 0.1), ([1, 1], [0, np.inf], 0.1), ([1, 1], [0, 0], 0.0)):
        with pytest.raises(ValueError, match="refuses"):
            pid.update(sp, y, dt)
    np.testing.assert_array_equal(pid.integral, before)


def test_calibration_and_zeroing():
    rig = load_rig()
    cal = Calibration(rig.chambers)
    c = rig.chambers[0].sensor
    np.testing.assert_allclose(cal.to_kpa([c.offset_counts] * rig.k), 0.0)
    np.testing.assert_allclose(cal.to_kpa([c.offset_counts + 1000] * rig.k), 1000 * c.kpa_per_count)
    cal.zero([400, 401, 402, 403])
    np.testing.assert_allclose(cal.to_kpa([400, 401, 402, 403]), 0.0)
    with pytest.raises(ValueError):
        cal.zero([1, 2])


def test_settled_needs_every_chamber_inside_for_the_dwell():
    sd = SettledDetector(tol_kpa=0.3, dwell_s=0.5)
    for _ in range(4):
        assert not sd.update([10, 5], [10.1, 5.2], 0.1)
    assert sd.update([10, 5], [10.1, 5.2], 0.1)
    assert not sd.update([10, 5], [10.1, 5.4], 0.1)  # one chamber out: restart the dwell
    assert sd.inside_s == 0.0


def test_supervisor_lifecycle_rejections_and_latches():
    rig = load_rig()
    sup = Supervisor(rig)
    assert sup.mode == "unconfigured"
    ok, why = sup.check_setpoint([1, 1, 1, 1])
    assert not ok and "unconfigured" in why
    sup.link_configured(True)
    assert sup.mode == "inactive"
    ok, why = sup.check_setpoint([1, 1, 1, rig.chambers[3].max_kpa + 1])
    assert not ok and "belly" in why and "outside its limits" in why  # rejected, not clamped
    ok, why = sup.check_setpoint([1, 1, 1])
    assert not ok and "4 chambers" in why
    assert sup.check_setpoint([1, 2, 3, 4]) == (True, "")
    sup.activate()
    assert sup.mode == "active"
    np.testing.assert_allclose(sup.allowed_duty(np.array([0.5, 0.5, 0.5, 0.5]), np.zeros(4)), 0.5)
    hot = rig.chambers[0].hard_max_kpa + 1
    over = sup.check_pressures(np.array([hot, 1, 1, 1]))
    assert over == [0] and sup.mode == "fault"
    np.testing.assert_allclose(sup.allowed_duty(np.array([0.5] * 4), np.array([hot, 1, 1, 1])),
                               [rig.safety.vent_duty, 0, 0, 0])
    assert sup.reset(np.array([hot, 1, 1, 1]), "test")[0] is False  # still over: refused
    assert sup.reset(np.array([5.0, 1, 1, 1]), "test") == (True, "")
    assert sup.mode == "inactive"  # back, but not active: a new setpoint is needed
    sup.engage_estop("test", "because")
    assert sup.mode == "estop" and not sup.check_setpoint([1, 1, 1, 1])[0]
    assert (sup.estop_source, sup.estop_reason) == ("test", "because")
    sup.engage_estop("other", "again")  # the stop in force keeps its first cause
    assert (sup.estop_source, sup.estop_reason) == ("test", "because")
    np.testing.assert_allclose(sup.allowed_duty(np.array([0.5] * 4), np.zeros(4)), 0.0)
    sup.reset(np.zeros(4), "test")
    assert sup.mode == "inactive" and (sup.estop_source, sup.estop_reason) == ("", "")
    kinds = [(e.kind, e.code) for e in sup.take_events()]
    assert ("fault", "overpressure:chest") in kinds and ("fault", "estop") in kinds
