"""Several lab machines, each a Linux network namespace on one virtual switch (a bridge in its own namespace).

Router in ``r`` (10.213.0.1), the bridge role in ``a``, the optimizer in ``b``, the monitor in ``c``. The
namespaces exist only for the test and are removed afterwards, also when it fails. Needs root and
iproute2 (``ip``); skipped with the reason otherwise.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess

import pytest

from tests.deploy import lab
from shared.config import load_rig
from tests.support import PYTHON, Proc, mannequin

pytestmark = pytest.mark.netns

SUBNET = "10.213.0"
HOSTS = {"r": 1, "a": 2, "b": 3, "c": 4}
PLACES = {"router": "r", "bridge": "a", "optimizer": "b", "monitor": "c", "operator": "c"}


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def _skip_reason() -> str | None:
    if shutil.which("ip") is None:
        return "iproute2 (`ip`) is missing: apt-get install iproute2"
    if os.geteuid() != 0:
        return "network namespaces need root"
    return None


class Lab:
    """Namespaces ``<prefix>-sw`` (the switch) and one per host, veth pairs, addresses."""

    def __init__(self, prefix: str):
        self.prefix = prefix
        self.ns = {h: f"{prefix}-{h}" for h in HOSTS}
        self.switch = f"{prefix}-sw"

    def up(self) -> None:
        sw = self.switch
        _ip("netns", "add", sw)
        _ip("-n", sw, "link", "add", "br0", "type", "bridge")
        _ip("-n", sw, "link", "set", "br0", "up")
        for host, n in HOSTS.items():
            ns = self.ns[host]
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", sw, "link", "add", f"p-{host}", "type", "veth", "peer", "name", "eth0", "netns", ns)
            _ip("-n", sw, "link", "set", f"p-{host}", "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{SUBNET}.{n}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    def down(self) -> None:
        for ns in [*self.ns.values(), self.switch]:
            _ip("netns", "del", ns, check=False)  # removes its veth ends too

    def where(self, name: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[PLACES[name]]]


def _remove_stale() -> None:
    """Namespaces left by a test run whose process died (SIGKILL skips finalizers)."""
    listing = _ip("netns", "list", check=False).stdout.split()
    for name in listing:
        if name.startswith("mqt") and "-" in name:
            pid = name[3:].split("-", 1)[0]
            if pid.isdigit() and not os.path.exists(f"/proc/{pid}"):
                _ip("netns", "del", name, check=False)


@pytest.fixture(scope="module")
def netlab():
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    _remove_stale()
    net = Lab(f"mqt{os.getpid()}")
    try:
        net.up()
    except subprocess.CalledProcessError as exc:
        net.down()
        pytest.skip(f"cannot create network namespaces here: {' '.join(exc.cmd)}: {exc.stderr.strip()}")
    try:
        ping = subprocess.run([*net.where("monitor"), "ping", "-c", "1", "-W", "2", f"{SUBNET}.1"],
                              capture_output=True, text=True)
        if shutil.which("ping") and ping.returncode != 0:
            pytest.fail(f"namespaces set up but c cannot reach r: {ping.stdout}{ping.stderr}")
        yield net
    finally:
        net.down()
        assert not any(n.startswith(net.prefix) for n in _ip("netns", "list", check=False).stdout.split())


ROUTER = f"{SUBNET}.1"


def test_acl_across_namespaces(netlab, tmp_path):
    ep = f"tcp/{ROUTER}:7447"
    out = lab.acl_scenario(netlab.where, tmp_path, ep, ep)
    assert "put from=optimizer" in out["bridge"]  # b → r → a
    assert "from=monitor" not in out["bridge"], out["bridge"]
    assert "query setpoint replies=0" in out["monitor"] and "query ** replies=0" in out["monitor"]
    assert "present=bridge,monitor" in out["monitor"]  # c sees a's presence through r


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is missing (Debian package openssl)")
def test_roles_by_certificate_across_namespaces(netlab, tmp_path):
    ep = f"tls/{ROUTER}:7448"
    out = lab.acl_scenario(netlab.where, tmp_path, ep, ep, secure=True)
    assert "put from=optimizer" in out["bridge"] and "from=monitor" not in out["bridge"], out["bridge"]
    assert "query setpoint replies=0" in out["monitor"]


def test_messages_cross_without_acl(netlab, tmp_path):
    ep = f"tcp/{ROUTER}:7447"
    out = lab.acl_scenario(netlab.where, tmp_path, ep, ep, acl=False)
    assert "put from=monitor" in out["bridge"] and "put from=optimizer" in out["bridge"]


def _real_stack(netlab, tmp_path, *, acl: bool, job: bool = False) -> str:
    """Router in r, simulation and bridge in a, scanner and optimizer in b, the monitor in c (client mode).

    With ``acl``, the router is router-acl.json5 and each service logs in as its role with its own
    client-acl.json5, as on a lab network. With ``job``, an operator in c then runs a shape job
    (``mannequin run``) that crosses every namespace. Returns the monitor's snapshot.
    """
    from tests.deploy.test_stack_real import SERVICES, _rig_copy

    names = SERVICES
    rig = _rig_copy(tmp_path)
    text = rig.read_text()
    assert "[simulation]\ntime_scale = 1.0" in text
    # the networks are tested here, not the skin: the e2e tests' coarser skin (600 nodes) spares the sim and
    # the optimizer most of the shipped one's solving; with a job, only the skin's settling lag runs faster
    # (as in tests/e2e): a job in under a minute
    rig.write_text(text.replace("[simulation]\ntime_scale = 1.0",
                                f"[simulation]\nnodes = 600\ntime_scale = {8.0 if job else 1.0}"))
    ep = f"tcp/{ROUTER}:7447"
    hosts = {"router": "r", "sim": "a", "bridge": "a", "scanner": "b", "optimizer": "b", "monitor": "c"}
    where = lambda name: ["ip", "netns", "exec", netlab.ns[hosts[name]]]  # noqa: E731

    def zenoh_args(role: str) -> list[str]:
        if not acl:
            return ["--mode", "client"]
        cfg = lab.derive("client-acl.json5", tmp_path / f"{role}.json5",
                         {'user: "monitor"': f'user: "{role}"', 'password: "change-me"': f'password: "{role}-secret"'})
        return ["--zenoh-config", str(cfg)]

    procs, commands = [], {}
    try:
        if acl:
            cfg = lab.derive("router-acl.json5", tmp_path / "router-acl.json5",
                             {"/etc/mannequin/zenoh-users.txt": str(lab.users_file(tmp_path))})
            procs.append(lab.start_router(where, cfg, ep, tmp_path))
        else:
            procs.append(Proc(where("router") + mannequin("router", "--listen", ep), "router", tmp_path))
            procs[-1].wait_for(r"mannequin router: ready", 30)
        for name in names:
            procs.append(Proc(where(name) + mannequin(name, "--rig", str(rig), "--connect", ep, *zenoh_args(name)),
                              name, tmp_path))
        for p in procs[1:]:
            p.wait_for(rf"mannequin {p.name}: ready", 90)
        mon = Proc(where("monitor") + mannequin("monitor", "--rig", str(rig), "--connect", ep, *zenoh_args("monitor"),
                                                "--snapshot-after", "60", "--snapshot-when-streaming"),
                   "monitor", tmp_path)  # the snapshot once the bridge's state and a cloud crossed (the cloud
        procs.append(mon)  # starts only when the scanner hears of the monitor's subscriber): no fixed wait
        assert mon.popen.wait(120) == 0, mon.output
        if acl:  # a setpoint for the real bridge: from the monitor's machine (denied), the optimizer's (accepted)
            rig_name = load_rig(rig).name
            for name in ("monitor", "optimizer"):
                cmd = Proc(where(name) + [PYTHON, *lab.ROLE, "command", name, "--config", zenoh_args(name)[1],
                                          "--connect", ep, "--rig-name", rig_name, "--kpa", "1.0,1.0,0.5,0.5"],
                           f"setpoint-{name}", tmp_path)
                procs.append(cmd)
                assert cmd.popen.wait(60) == 0, cmd.output
                commands[name] = cmd.output
        if job:  # optimizer in b → bridge in a → sim in a → scanner in b → optimizer; the operator in c
            run = Proc(where("monitor") + mannequin("run", "dev_01", "--rig", str(rig), "--connect", ep,
                                                    *zenoh_args("monitor"), "--max-steps", "1", "--max-actuations", "2",
                                                    "--initial", "3,3,3,3", "--timeout", "300"), "run", tmp_path)
            procs.append(run)
            assert run.popen.wait(360) == 0, run.output
            commands["run"] = run.output
    finally:
        for p in reversed(procs):
            p.stop()
    out = mon.output
    assert "bridge: " in out and "no state yet" not in out, out  # bridge/state crossed a → r → c
    services = out.splitlines()[[i for i, line in enumerate(out.splitlines()) if "optimizer" in line][0] + 2]
    assert services.count("up") >= len(names), out
    if "scanner" in names:
        assert " 0 frames" not in out, out  # clouds crossed b → r → c (and sim/surface a → r → b)
    if acl:
        assert "query setpoint replies=0" in commands["monitor"], commands["monitor"]
        assert "reply accepted=True" in commands["optimizer"], commands["optimizer"]
    if job:
        assert re.search(r"job job-\S+: done", commands["run"]), commands["run"]
    return out


def test_real_services_across_namespaces_and_a_job_completes(netlab, tmp_path):
    _real_stack(netlab, tmp_path, acl=False, job=True)


def test_real_services_with_access_control(netlab, tmp_path):
    """The roles of router-acl.json5 let every real service do its job (a missing rule fails silently)."""
    _real_stack(netlab, tmp_path, acl=True)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is missing (Debian package openssl)")
def test_tls_across_namespaces(netlab, tmp_path):
    ep = f"tls/{ROUTER}:7448"
    out = lab.tls_scenario(netlab.where, tmp_path, ep, ep)
    assert out["stranger_rc"] == 2 and "connect failed" in out["stranger"], out["stranger"]
    assert "connected" in out["trusted"] and "put from=optimizer" in out["bridge"]
