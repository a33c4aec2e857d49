"""A busy moment is not a lost link: a report gap shorter than ``stale_report_s`` stops the motors, no fault.

The gap lengths come from bench/report_gaps.py (largest seen on a loaded 2-core machine: ~0.2 s).
"""

from __future__ import annotations

import numpy as np

from tests.support import wait_until


def test_a_short_report_gap_does_not_fault_a_real_loss_does(rig_factory, stack):
    rig = rig_factory()
    emu, bridge, rec = stack(rig)
    assert bridge.request_setpoint([6.0, 6.0, 6.0, 6.0])[0]
    wait_until(lambda: rec.states and rec.states[-1].settled, 60, "settled")
    gap_s = 0.4  # twice the largest gap measured under load, well below the 1 s limit
    assert gap_s < rig.safety.stale_report_s / 2
    n = len(rec.states)
    emu.go_silent(gap_s)
    # without reports the motors keep their last duty for blind_hold_s at most, then stop
    wait_until(lambda: bridge.last_state.duty == [0.0] * 4, 2 * gap_s + 1, "motors stopped while blind")
    wait_until(lambda: bridge.counters["reports"] > 0 and bridge._stale_ticks == 0 and len(rec.states) > n + 30,
               10, "reports again and a second of ticks")
    assert "stale_reports" not in rec.codes("fault")
    assert all(s.mode == "active" for s in rec.states[n:])
    wait_until(lambda: rec.states[-1].settled, 10, "still in control after the gap")

    # a real loss: the fault comes after the limit, the motors stay stopped, and it clears afterwards
    emu.go_silent()
    limit_s = rig.safety.stale_report_s
    wait_until(lambda: "stale_reports" in bridge.supervisor.faults, limit_s + 3, "the stale_reports fault")
    # the supervisor holds the fault before the next tick publishes it: wait for the published state
    wait_until(lambda: any(s.mode == "fault" for s in rec.states[n:]), 5, "a published state in fault mode")
    assert np.all(emu.duty() == 0)
    emu.resume()
    wait_until(lambda: bridge.supervisor.mode == "inactive", 5, "recovered to inactive")
