"""A bridge fault that comes after the rig settled, while the scan is taken, spoils that scan (issue 17.1).

The decision in ``ServicePlant._actuate`` with the bridge's state stream fed by hand: the states arrive
through the plant's own subscriber callback on a real in-process Zenoh session; the command, the settle
wait and the capture are replaced, because the point is what the plant does with a fault that appears
and clears between them (the whole stack's fault path is tests/e2e/test_crashes.py).
"""

from types import SimpleNamespace

import numpy as np
import pytest

from optimizer_service.service_plant import RigFault, ServicePlant
from shared import messages as msg
from shared.config import ZenohConfig, load_rig
from shared.keys import Keys
from shared.session import ServiceSession, make_zenoh_config

A = np.array([2.0, 1.0, 0.0, 0.5])


def _state(mode, faults=(), **estop):
    z = [0.0] * 4
    return msg.BridgeState(seq=1, stamp_ns=1, mono_ns=1, mode=mode, measured_kpa=A.tolist(), setpoint_kpa=A.tolist(),
                           duty=z, settled=mode == "active", faults=list(faults), **estop)


def _feed(plant, state):
    plant._on_state(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: msg.encode(state))))


@pytest.fixture
def plant():
    rig = load_rig()
    session = ServiceSession("optimizer", Keys(rig.name), make_zenoh_config(ZenohConfig(mode="peer", listen=[],
                                                                                        connect=[])))
    p = ServicePlant(rig, session)
    frame = SimpleNamespace(points_np=lambda: np.zeros((10, 3)), normals=None)
    p.command = lambda a: None
    p._wait_state = lambda *args, **kwargs: _state("active")
    p._wait_bridge = lambda: None
    p.frame = frame
    yield p
    p.close()
    session.close()


def test_a_fault_that_came_and_went_during_the_scan_fails_the_actuation(plant):
    def scan(after_ns):
        _feed(plant, _state("fault", ["stale_reports"]))  # the microcontroller went silent for a moment
        _feed(plant, _state("active"))  # and is back by the end of the capture
        return plant.frame

    plant._settled_scan = scan
    with pytest.raises(RigFault, match=r"during the scan .*\(stale_reports\)"):
        plant._actuate(A)


def test_without_a_fault_the_scan_counts_and_an_earlier_fault_is_not_held_against_it(plant):
    _feed(plant, _state("fault", ["link_lost"]))  # before this actuation's command: not its business
    plant._settled_scan = lambda after_ns: plant.frame
    m = plant._actuate(A)
    assert m.points_m.shape == (10, 3)


def test_an_estop_fails_the_actuation_saying_who_engaged_it_and_why(plant):
    stop = _state("estop", estop_source="operator", estop_reason="hand in the rig")

    def scan(after_ns):
        _feed(plant, stop)
        return plant.frame

    plant._settled_scan = scan
    with pytest.raises(RigFault, match=r"during the scan .*\(emergency stop engaged by operator: hand in the rig\)"):
        plant._actuate(A)
    # and while waiting for the bridge to settle (the plant's own wait, not the fixture's stand-in)
    with pytest.raises(RigFault, match=r"bridge is in estop: emergency stop engaged by operator: hand in the rig$"):
        ServicePlant._wait_state(plant, lambda s: True, 1.0, "a state")
