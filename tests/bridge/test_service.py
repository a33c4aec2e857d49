"""`mannequin emulator` + `mannequin bridge` as separate processes with a router; a client over Zenoh."""

from __future__ import annotations

import subprocess
import threading

import zenoh

from shared import messages as m
from shared.config import DEFAULT_RIG, ZenohConfig, calibration_path
from shared.keys import Keys
from shared.session import ServiceSession, make_zenoh_config
from tests.support import ROOT, Proc, mannequin, wait_until

KEYS = Keys("sim")


def _query(session, key, payload: bytes, type_, timeout_s=5.0):
    for reply in session.get(key, payload=payload, timeout=timeout_s):
        if reply.ok is not None:
            return m.decode(reply.ok.payload.to_bytes(), type_)
        raise AssertionError(f"error reply: {reply.err.payload.to_bytes()!r}")
    raise AssertionError(f"no reply on {key}")


def test_bridge_and_emulator_processes_over_zenoh(router, tmp_path):
    """Beside the rig file lies a truncated skin-model calibration: the bridge and `mannequin vent` never read it."""
    link = str(tmp_path / "tty")
    rig = tmp_path / "lab.toml"
    rig.write_bytes(DEFAULT_RIG.read_bytes())
    calibration_path(rig).write_text('rig = "sim"\nchambers = ["chest", "upper_wa')  # a torn write
    emu = Proc(mannequin("emulator", "--link", link, "--time-scale", "2", "--connect", router), "emulator", tmp_path)
    bridge = None
    try:
        emu.wait_for(r"mannequin emulator: ready", 30)
        bridge = Proc(mannequin("bridge", "--rig", str(rig), "--port", link, "--rate-hz", "60", "--connect", router),
                      "bridge", tmp_path)
        bridge.wait_for(r"mannequin bridge: ready", 30)
        conf = make_zenoh_config(ZenohConfig(connect=[router]))
        with ServiceSession("client-test", KEYS, conf) as ss:  # its setpoints name its token: the bridge's owner
            z = ss.session
            states: list[m.BridgeState] = []
            events: list[m.Event] = []
            lock = threading.Lock()
            sub_s = z.declare_subscriber(KEYS.bridge_state, zenoh.handlers.RingChannel(8))
            sub_e = z.declare_subscriber(KEYS.bridge_events, zenoh.handlers.FifoChannel(256))

            def drain():
                with lock:
                    while (s := sub_s.try_recv()) is not None:
                        states.append(m.decode(s.payload.to_bytes(), m.BridgeState))
                    while (e := sub_e.try_recv()) is not None:
                        events.append(m.decode(e.payload.to_bytes(), m.Event))
                    return states[-1] if states else None

            wait_until(lambda: (s := drain()) is not None and s.mode == "inactive", 20, "bridge inactive on the bus")
            wait_until(lambda: [str(r.ok.key_expr) for r in z.liveliness().get(KEYS.health("bridge"), timeout=1)
                                if r.ok] == [KEYS.health("bridge")], 10, "the bridge's liveliness token")

            anonymous = _query(z, KEYS.bridge_setpoint, m.encode(m.SetpointRequest(pressure_kpa=[8, 6, 4, 9])),
                               m.SetpointReply)
            assert not anonymous.accepted and "names no liveliness token" in anonymous.reason, anonymous
            ok = _query(z, KEYS.bridge_setpoint, m.encode(m.SetpointRequest(pressure_kpa=[8, 6, 4, 9],
                                                                            source=ss.service, request_id="a")),
                        m.SetpointReply)
            assert ok.accepted and ok.request_id == "a" and ok.setpoint_kpa == [8, 6, 4, 9], ok
            wait_until(lambda: (s := drain()) is not None and s.settled and s.setpoint_kpa == [8, 6, 4, 9],
                       20, "settled state over Zenoh")

            bad = _query(z, KEYS.bridge_setpoint, m.encode(m.SetpointRequest(pressure_kpa=[10, 8, 6, 30],
                                                                             source=ss.service)), m.SetpointReply)
            assert not bad.accepted and "belly" in bad.reason and "outside its limits" in bad.reason
            garbage = _query(z, KEYS.bridge_setpoint, b"\x93\xff not msgpack", m.SetpointReply)
            assert not garbage.accepted and "SetpointRequest" in garbage.reason
            wait_until(lambda: drain() and any(e.code == "bad_payload" for e in events), 5, "bad_payload event")
            assert drain().setpoint_kpa == [8, 6, 4, 9]  # nothing changed, loop still running

            st = _query(z, KEYS.bridge_status, b"", m.ServiceStatus)
            assert st.service == "bridge" and st.info["firmware"]["n_channels"] == 4
            assert st.info["counters"]["bad_payloads"] == 1 and st.info["counters"]["rejected_setpoints"] == 1
            assert st.info["setpoint_source"] == "client-test"
            assert st.info["link"]["frames"] > 0

            z.put(KEYS.bridge_estop, m.encode(m.EstopRequest(action="engage", source="test")))
            wait_until(lambda: (s := drain()) is not None and s.mode == "estop", 5, "estop by put")
            r = _query(z, KEYS.bridge_estop, m.encode(m.EstopRequest(action="reset", source="test")), m.EstopReply)
            assert r.ok and not r.engaged
            wait_until(lambda: (s := drain()) is not None and s.mode == "inactive", 5, "reset by query")
            bridge.wait_for(r"bridge CRITICAL fault estop: emergency stop engaged by test", 5)  # every fault in its log

            vent = subprocess.run(mannequin("vent", "--rig", str(rig), "--connect", router, "--timeout", "20"), cwd=ROOT,
                                  capture_output=True, text=True, timeout=60)
            assert vent.returncode == 0, (vent.stdout + vent.stderr, _query(z, KEYS.bridge_status, b"", m.ServiceStatus), drain())
            assert "vented: every chamber" in vent.stdout and "Traceback" not in vent.stderr
            bridge.wait_for(r"bridge WARNING info vent: vent requested by operator", 5)
            assert max(abs(x) for x in drain().measured_kpa) <= 0.3
            sub_s.undeclare()
            sub_e.undeclare()
        assert bridge.stop() == 0, bridge.output
        assert emu.stop() == 0, emu.output
    finally:
        if bridge is not None:
            bridge.stop()
        emu.stop()
