"""Venting: from any mode (a latched fault included), after a fault mid-job, and when the setpoint's owner dies.

Emulator on a real pty and the bridge in-process; the owner test adds a router, the bridge's Zenoh face
and an "optimizer" in its own process that is killed with SIGKILL.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap

import numpy as np

from firmware_bridge.service import BridgeService
from shared import messages as m
from shared.keys import Keys
from shared.session import ServiceSession, make_zenoh_config
from simulation.emulator import Emulator
from tests.bridge.conftest import Recorder, make_rig
from tests.support import ROOT, wait_until

VENTED_KPA = 0.3  # true pressure of every chamber after a vent (the bridge stops within 0.15 kPa measured)
# from 10 kPa the syringes need ~2 s of the emulator's simulated time, which pauses while its thread is starved
# of CPU: the bound is on that clock; the wall clock only gives a deadline (a loaded machine runs it slower)
VENT_SIM_S = 10.0
VENT_WAIT_S = 60.0


def _true_max(emu) -> float:
    return float(np.max(np.abs(emu.true_pressures_kpa())))


def _settle(bridge, sp, timeout_s=60.0):  # a precondition: generous under load
    ok, reason, _ = bridge.request_setpoint(sp, "test")
    assert ok, reason
    wait_until(lambda: (s := bridge.last_state) is not None and s.settled and s.setpoint_kpa == sp, timeout_s,
               f"settled at {sp}")


def test_vent_works_while_faulted(rig_factory, stack):
    """A latched over-pressure fault refuses setpoints, yet a vent brings every chamber to 0 kPa."""
    emu, bridge, rec = stack(rig_factory())
    _settle(bridge, [8.0, 6.0, 6.0, 6.0])
    # a squeeze above the chest's hard maximum 12.5 kPa: latched until reset (small enough that the
    # syringe, pushed in for 8 kPa, still has the stroke to take the extra gas out)
    emu.inject_overpressure(0, 12.8)
    wait_until(lambda: bridge.supervisor.mode == "fault", 5, "the over-pressure fault")
    assert not bridge.request_setpoint([0.0, 0.0, 0.0, 0.0], "test")[0]  # the controller is latched
    assert _true_max(emu) > 5.0  # faulted, the other chambers hold their pressure
    ok, note = bridge.request_vent("test", "faulted rig")
    assert ok, note
    t0 = emu.sim_time_s
    wait_until(lambda: _true_max(emu) <= VENTED_KPA, VENT_WAIT_S, "every chamber at atmosphere")
    took = emu.sim_time_s - t0
    wait_until(lambda: "vented" in rec.codes("info"), 10, "the vented event")
    assert bridge.supervisor.mode == "fault" and "overpressure:chest" in bridge.supervisor.faults  # still latched
    assert "vent" in rec.codes("info") and not bridge.venting
    assert took < VENT_SIM_S, took
    # vented means at atmosphere, not pulled into a vacuum
    assert float(np.min(emu.true_pressures_kpa())) > -VENTED_KPA


def test_a_fault_mid_job_ends_at_zero_pressure(tmp_path, stack):
    """Reports stop mid-job (stale_reports fault); the job's safe end asks for a vent while the bridge is faulted."""
    rig = make_rig(tmp_path)
    emu, bridge, rec = stack(rig)
    _settle(bridge, [5.0, 3.0, 3.0, 5.0])
    stale_s = rig.safety.stale_report_s
    emu.go_silent(3 * stale_s + 0.5)
    wait_until(lambda: "stale_reports" in bridge.supervisor.faults, 3 * stale_s + 5, "the stale_reports fault")
    ok, note = bridge.request_vent("optimizer", "job failed: bridge in fault")
    assert ok, note
    assert not bridge.request_setpoint([5.0, 3.0, 3.0, 5.0], "optimizer")[0]  # no re-pressurising while venting
    wait_until(lambda: _true_max(emu) <= VENTED_KPA, 3 * stale_s + 0.5 + VENT_WAIT_S, "0 kPa after the fault")
    wait_until(lambda: "vented" in rec.codes("info"), 5, "the vented event")
    assert bridge.supervisor.mode == "inactive"  # the self-clearing fault went; nothing restarts by itself


def test_vent_under_estop_waits_for_the_reset(rig_factory, stack):
    emu, bridge, rec = stack(rig_factory())
    _settle(bridge, [4.0, 0.0, 0.0, 0.0])
    bridge.request_estop("engage", "test")
    wait_until(lambda: bridge.supervisor.mode == "estop", 5, "estop")
    ok, note = bridge.request_vent("test")
    assert ok and "emergency stop" in note
    assert bridge.venting and _true_max(emu) > 3.0  # the firmware holds the motors
    assert bridge.request_estop("reset", "test")[0]
    wait_until(lambda: _true_max(emu) <= VENTED_KPA, VENT_WAIT_S, "vented after the reset")


OWNER = textwrap.dedent("""
    import sys, time
    from shared import messages as m
    from shared.keys import Keys
    from shared.session import ServiceSession, make_zenoh_config
    conf = make_zenoh_config(mode="client", connect=[sys.argv[1]], listen=[])
    with ServiceSession("optimizer", Keys("sim"), conf) as ss:
        req = m.SetpointRequest(pressure_kpa=[6.0, 4.0, 4.0, 6.0], source="optimizer")
        while True:
            replies = [r for r in ss.session.get(Keys("sim").bridge_setpoint, payload=m.encode(req), timeout=2) if r.ok]
            if replies and m.decode(replies[0].ok.payload.to_bytes(), m.SetpointReply).accepted:
                break
            time.sleep(0.2)
        print("setpoint accepted", flush=True)
        time.sleep(3600)
""")


def test_the_bridge_vents_when_the_optimizer_dies_mid_job(router, tmp_path):
    rig = make_rig(tmp_path)
    rec = Recorder()
    emu = Emulator(rig).start()
    service = None
    owner = None
    try:
        conf = make_zenoh_config(mode="client", connect=[router], listen=[])
        service = BridgeService(rig, ServiceSession("bridge", Keys("sim"), conf))
        bridge = service.bridge
        bridge.on_event = lambda e: (rec.event(e), service._publish_event(e))
        service.start()
        wait_until(lambda: bridge.supervisor.mode == "inactive", 10, "bridge handshake")
        owner = subprocess.Popen([sys.executable, "-c", OWNER, router], cwd=ROOT, stdout=subprocess.PIPE, text=True)
        assert owner.stdout.readline().strip() == "setpoint accepted"
        wait_until(lambda: (s := bridge.last_state) is not None and s.settled, 60, "settled at the job's setpoint")
        assert bridge.setpoint_source == "optimizer" and _true_max(emu) > 5.0
        owner.send_signal(signal.SIGKILL)  # a crash: no safe end of its own
        owner.wait(5)
        wait_until(lambda: _true_max(emu) <= VENTED_KPA, VENT_WAIT_S, "0 kPa after the optimizer died")
        vents = [e for e in rec.events if e.code == "vent"]
        assert vents and "optimizer vanished" in vents[0].message
    finally:
        if owner is not None and owner.poll() is None:
            owner.kill()
        if service is not None:
            service.close()
        emu.stop()
