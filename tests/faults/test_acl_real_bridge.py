"""Access control against the real bridge (not a stand-in): a monitor can neither set a pressure nor engage or
reset the emergency stop; an operator can do all three; a monitor's copy of the operator client's liveliness
token does not keep that client's setpoint held once the client is gone.

A router with deploy/zenoh/router-acl.json5, the real ``mannequin sim`` (emulated microcontroller on a pty)
and ``mannequin bridge`` logged in with their roles; the test's own clients log in as monitor and operator.
What the bridge did is read from bridge/state (which every role may read), not from a reply.
"""

from __future__ import annotations

import zenoh

from shared import messages as msg
from shared.config import load_rig
from shared.keys import Keys
from tests.deploy import lab
from tests.e2e.stack import write_test_rig
from tests.support import Proc, free_tcp_port, mannequin, wait_until


OWNER = "client-acl-test"  # the operator's client: a token name the operator role may declare


def _client_config(tmp, role: str, endpoint: str):
    path = lab.derive("client-acl.json5", tmp / f"client-{role}.json5",
                      {"tcp/mannequin-router.lab:7447": endpoint, 'user: "monitor"': f'user: "{role}"',
                       'password: "change-me"': f'password: "{role}-secret"'})
    return path


class States:
    """The newest bridge/state, decoded on the caller's thread."""

    def __init__(self, session, keys: Keys):
        self.sub = session.declare_subscriber(keys.bridge_state, zenoh.handlers.RingChannel(1))

    def newest(self) -> msg.BridgeState:
        return msg.decode(self.sub.recv().payload.to_bytes(), msg.BridgeState)

    def after(self, t_ns: int) -> msg.BridgeState:
        return wait_until(lambda: (s := self.newest()).stamp_ns > t_ns and s, 10, "a newer bridge state")


def _setpoint(session, keys, kpa, role):
    req = msg.SetpointRequest(pressure_kpa=kpa, source=role, request_id=role)
    session.put(keys.bridge_setpoint, msg.encode(req))
    return [r for r in session.get(keys.bridge_setpoint, payload=msg.encode(req), timeout=3.0) if r.ok]


def _estop(session, keys, action, role):
    req = msg.EstopRequest(action=action, source=role, reason="acl test")
    session.put(keys.bridge_estop, msg.encode(req))
    return [r for r in session.get(keys.bridge_estop, payload=msg.encode(req), timeout=3.0) if r.ok]


def test_monitor_cannot_command_the_real_bridge_and_an_operator_can(tmp_path):
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = lab.derive("router-acl.json5", tmp_path / "router-acl.json5",
                     {"/etc/mannequin/zenoh-users.txt": str(lab.users_file(tmp_path))})
    rig_path = write_test_rig(tmp_path)
    rig = load_rig(rig_path)
    keys = Keys(rig.name)
    procs = [lab.start_router(lab.local, cfg, endpoint, tmp_path)]
    try:
        for name in ("sim", "bridge"):
            proc = Proc(mannequin(name, "--rig", str(rig_path), "--zenoh-config",
                                  str(_client_config(tmp_path, name, endpoint))), name, tmp_path)
            procs.append(proc)
        for proc in procs[1:]:
            proc.wait_for(rf"mannequin {proc.name}: ready", 120)
        monitor = zenoh.open(zenoh.Config.from_file(str(_client_config(tmp_path, "monitor", endpoint))))
        operator = zenoh.open(zenoh.Config.from_file(str(_client_config(tmp_path, "operator", endpoint))))
        try:
            states = States(monitor, keys)  # reading is allowed to everyone
            first = wait_until(lambda: (s := states.newest()).mode == "inactive" and s, 60, "the bridge inactive")

            # the monitor: no setpoint, no estop engage, no reset reaches the bridge
            assert _setpoint(monitor, keys, [2.0] * rig.k, "monitor") == []
            assert _estop(monitor, keys, "engage", "monitor") == []
            s = states.after(first.stamp_ns)
            assert s.mode == "inactive" and s.setpoint_kpa == [0.0] * rig.k, s

            # the operator's client owns its setpoint by its liveliness token; the monitor's copy of that token
            # is dropped by the router (deploy/zenoh: each role declares only its own tokens)
            owner = operator.liveliness().declare_token(keys.health(OWNER))
            forged = monitor.liveliness().declare_token(keys.health(OWNER))

            # the operator: the setpoint is applied, the estop engages ...
            replies = _setpoint(operator, keys, [2.0] * rig.k, OWNER)
            assert len(replies) == 1 and msg.decode(replies[0].ok.payload.to_bytes(), msg.SetpointReply).accepted
            wait_until(lambda: (s := states.newest()).mode == "active" and s.setpoint_kpa == [2.0] * rig.k, 20,
                       "the operator's setpoint in force")
            replies = _estop(operator, keys, "engage", "operator")
            assert len(replies) == 1 and msg.decode(replies[0].ok.payload.to_bytes(), msg.EstopReply).engaged
            wait_until(lambda: states.newest().mode == "estop", 20, "the estop engaged")

            # ... the monitor cannot reset it, the operator can
            assert _estop(monitor, keys, "reset", "monitor") == []
            t = states.newest().stamp_ns
            assert states.after(t + 500_000_000).mode == "estop"
            replies = _estop(operator, keys, "reset", "operator")
            assert len(replies) == 1 and not msg.decode(replies[0].ok.payload.to_bytes(), msg.EstopReply).engaged
            wait_until(lambda: states.newest().mode != "estop", 20, "the estop reset")
            bridge_log = procs[2].output  # every estop and rejected setpoint is a line there, with its source
            assert "by monitor" not in bridge_log and "from monitor" not in bridge_log, bridge_log[-2000:]

            # the client goes: its setpoint is vented, though the monitor still "holds" a copy of its token
            assert states.newest().setpoint_kpa == [2.0] * rig.k
            owner.undeclare()
            wait_until(lambda: states.newest().setpoint_kpa == [0.0] * rig.k, 20, "the vent after the owner went")
            procs[2].wait_for(rf"vent requested by bridge \({OWNER} vanished", 10)
            assert forged is not None  # held until here
        finally:
            states.sub.undeclare()
            monitor.close()
            operator.close()
    finally:
        for p in reversed(procs):
            p.stop()
