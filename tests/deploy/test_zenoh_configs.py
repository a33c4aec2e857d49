"""The JSON5 configs in deploy/zenoh load in the installed Zenoh, and the ACL and TLS ones do their job.

These run on loopback; tests/deploy/test_netns.py runs the same scenarios across network namespaces.
"""

from __future__ import annotations

import json
import shutil

import pytest
import zenoh

from shared.keys import Keys
from shared.session import make_zenoh_config, services_present
from tests.deploy import lab
from tests.support import free_tcp_port, wait_until

CONFIGS = sorted(lab.ZENOH_DIR.glob("*.json5"))


def test_the_expected_configs_exist():
    names = {p.name for p in CONFIGS}
    assert {"local.json5", "router.json5", "client.json5", "router-tls.json5", "client-tls.json5",
            "router-acl.json5", "client-acl.json5", "router-secure.json5"} <= names


def test_secure_router_has_the_same_rules_as_the_acl_router():
    """router-secure.json5 repeats router-acl.json5's rules with roles by certificate: keep them in step."""
    acl = json.loads(zenoh.Config.from_file(str(lab.ZENOH_DIR / "router-acl.json5")).get_json("access_control"))
    sec = json.loads(zenoh.Config.from_file(str(lab.ZENOH_DIR / "router-secure.json5")).get_json("access_control"))
    for s in acl["subjects"]:
        s["cert_common_names"], s["usernames"] = s["usernames"], None
    assert sec == acl
    tls = zenoh.Config.from_file(str(lab.ZENOH_DIR / "router-tls.json5"))
    secure = zenoh.Config.from_file(str(lab.ZENOH_DIR / "router-secure.json5"))
    assert secure.get_json("transport/link/tls") == tls.get_json("transport/link/tls")


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_config_loads(path):
    conf = zenoh.Config.from_file(str(path))
    mode = conf.get_json("mode").strip('"')
    assert mode == ("router" if path.name.startswith("router") else "client" if "client" in path.name else "peer")
    assert conf.get_json("scouting/multicast/enabled") == "false"  # unreliable in containers, off everywhere
    make_zenoh_config(config_file=path)  # and through the helper every service uses


def test_local_config_listens_on_loopback():
    conf = zenoh.Config.from_file(str(lab.ZENOH_DIR / "local.json5"))
    assert conf.get_json("listen/endpoints") == '["tcp/127.0.0.1:0"]'


def test_acl_config_is_enforced_and_default_deny():
    conf = zenoh.Config.from_file(str(lab.ZENOH_DIR / "router-acl.json5"))
    assert conf.get_json("access_control/enabled") == "true"
    assert conf.get_json("access_control/default_permission") == '"deny"'


def test_a_typo_in_an_acl_rule_is_an_error():
    text = (lab.ZENOH_DIR / "router-acl.json5").read_text().replace('"declare_queryable"', '"declare_queriable"', 1)
    with pytest.raises(zenoh.ZError, match="declare_queriable"):
        zenoh.Config.from_json5(text)


def test_acl_monitor_is_denied_optimizer_arrives(tmp_path):
    port = free_tcp_port()
    out = lab.acl_scenario(lab.local, tmp_path, f"tcp/127.0.0.1:{port}", f"tcp/127.0.0.1:{port}")
    assert "from=monitor" not in out["bridge"], out["bridge"]
    assert "query setpoint replies=0" in out["monitor"] and "query ** replies=0" in out["monitor"]
    assert "query setpoint replies=1" in out["optimizer"]
    assert "present=bridge,monitor" in out["monitor"]  # reading presence is allowed
    assert "query vent replies=0" in out["monitor"] and "query vent replies=1" in out["operator"]


@pytest.mark.parametrize("secure", [False, pytest.param(True, marks=pytest.mark.skipif(
    shutil.which("openssl") is None, reason="openssl is missing"))], ids=["users", "certificates"])
def test_without_acl_the_monitor_gets_through(tmp_path, secure):
    """The control experiment: the same scenario on a router without access control."""
    port = free_tcp_port()
    proto, host = ("tls", "localhost") if secure else ("tcp", "127.0.0.1")
    out = lab.acl_scenario(lab.local, tmp_path, f"{proto}/127.0.0.1:{port}", f"{proto}/{host}:{port}", acl=False,
                           secure=secure)
    assert "put from=monitor" in out["bridge"] and "query from=monitor" in out["bridge"]
    assert "query setpoint replies=1" in out["monitor"]


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is missing (Debian package openssl)")
def test_roles_by_certificate(tmp_path):
    port = free_tcp_port()
    out = lab.acl_scenario(lab.local, tmp_path, f"tls/127.0.0.1:{port}", f"tls/localhost:{port}", secure=True)
    assert "from=monitor" not in out["bridge"], out["bridge"]
    assert "query setpoint replies=0" in out["monitor"] and "query ** replies=0" in out["monitor"]
    assert "query setpoint replies=1" in out["optimizer"] and "present=bridge,monitor" in out["monitor"]
    assert "query vent replies=0" in out["monitor"] and "query vent replies=1" in out["operator"]


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is missing (Debian package openssl)")
def test_tls_needs_the_lab_ca(tmp_path):
    port = free_tcp_port()
    out = lab.tls_scenario(lab.local, tmp_path, f"tls/127.0.0.1:{port}", f"tls/localhost:{port}")
    assert out["stranger_rc"] == 2 and "connect failed" in out["stranger"], out["stranger"]
    assert "connected" in out["trusted"]


def test_router_runs_from_its_config_file(tmp_path):
    port = free_tcp_port()
    cfg = lab.derive("router.json5", tmp_path / "router.json5", {"tcp/0.0.0.0:7447": f"tcp/127.0.0.1:{port}"})
    router = lab.start_router(lab.local, cfg.resolve(), None, tmp_path)  # endpoints from the file
    try:
        assert f"listening on tcp/127.0.0.1:{port}" in router.output
    finally:
        assert router.stop() == 0, router.output


# For each role: the liveliness tokens it may declare, and ones it must not (another role's presence).
TOKENS = {
    "bridge": ({"bridge"}, {"optimizer", "scanner", "client-calibrate"}),
    "sim": ({"sim", "emulator"}, {"bridge", "optimizer"}),
    "scanner": ({"scanner"}, {"bridge", "optimizer"}),
    "optimizer": ({"optimizer"}, {"bridge", "scanner", "client-calibrate"}),
    "operator": ({"client-calibrate", "client-4711", "vent", "status"}, {"optimizer", "bridge", "scanner", "sim"}),
    "monitor": ({"monitor", "status"}, {"optimizer", "bridge", "client-calibrate", "vent"}),
}


def _acl_session(tmp_path, role: str, endpoint: str) -> zenoh.Session:
    conf = zenoh.Config.from_file(str(lab.ZENOH_DIR / "client-acl.json5"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    for item in lab.acl_user(role):
        key, _, value = item.partition("=")
        conf.insert_json5(key, value)
    return zenoh.open(conf)


def test_acl_binds_each_liveliness_token_to_its_role(tmp_path):
    """Presence decides who owns the rig (the bridge vents when its setpoint's sender loses its token), so a
    role's copy of another's token must never reach anyone: neither show a service that is not there, nor
    keep one present that has gone."""
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = lab.derive("router-acl.json5", tmp_path / "router-acl.json5",
                     {"/etc/mannequin/zenoh-users.txt": str(lab.users_file(tmp_path))})
    router = lab.start_router(lab.local, cfg, endpoint, tmp_path)
    sessions = {}
    try:
        watcher = sessions["watcher"] = _acl_session(tmp_path, "monitor", endpoint)
        for role, (own, forged) in TOKENS.items():
            keys = Keys(f"acl-{role}")  # a rig of its own: what shows there was declared by this role alone
            s = sessions[role] = _acl_session(tmp_path, role, endpoint)
            # the forged first: on one link they arrive before the own ones, if the router lets them through
            tokens = [s.liveliness().declare_token(keys.health(n)) for n in sorted(forged) + sorted(own)]
            seen = wait_until(lambda: own <= (p := set(services_present(watcher, keys, 0.5))) and p, 20,
                              f"the {role}'s own tokens")
            assert seen == own, (role, seen)
            assert len(tokens) == len(own) + len(forged)  # held until here

        # nor keep another's presence alive: a monitor's copy of the calibrating client's token (the owner
        # of the setpoint in force) must not hide that client's death from the bridge
        keys = Keys("acl-owner")
        changes = []
        sub = watcher.liveliness().declare_subscriber(keys.health_all, lambda s: changes.append(
            (keys.service_of_health_key(str(s.key_expr)), s.kind == zenoh.SampleKind.PUT)), history=True)
        owner = sessions["operator"].liveliness().declare_token(keys.health("client-calibrate"))
        wait_until(lambda: ("client-calibrate", True) in changes, 20, "the client's token")
        forged = sessions["monitor"].liveliness().declare_token(keys.health("client-calibrate"))
        marker = sessions["monitor"].liveliness().declare_token(keys.health("monitor"))  # after the forged one
        wait_until(lambda: ("monitor", True) in changes, 20, "the monitor's own token")
        owner.undeclare()  # the client ends (or dies): its presence must go, whoever else claims the name
        wait_until(lambda: ("client-calibrate", False) in changes, 20, "the client's token to go")
        sub.undeclare()
        assert forged is not None and marker is not None  # held until here
    finally:
        for s in reversed(list(sessions.values())):
            s.close()
        assert router.stop() == 0, router.output
