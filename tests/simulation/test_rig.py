"""The virtual rig: the world follows true pressures with the settling lag; the rig process publishes it."""

import os
import signal

import msgspec
import numpy as np
import psutil
import pytest
import zenoh

from shared import messages as msg
from shared.config import RIGS_DIR, ZenohConfig, load_rig
from shared.keys import Keys
from shared.session import make_zenoh_config, open_session
from simulation.rig import VirtualWorld
from tests.deploy.helpers import pid_alive
from tests.support import Proc, mannequin, wait_until


@pytest.fixture(scope="module")
def rig():
    return load_rig()


def test_world_lags_behind_the_equilibrium_then_settles(rig):
    world = VirtualWorld(rig)
    rest = world.update(np.zeros(rig.k), 0.0)
    assert rest.settled and world.solves == 0  # nothing moved: no solve
    tau = rig.simulation.settle_tau_s / rig.simulation.time_scale
    p = np.array([8.0, 0.0, 0.0, 0.0])
    first = world.update(p, 0.0)
    assert world.solves == 1 and not first.settled
    np.testing.assert_allclose(first.vertices_m, rest.vertices_m)  # no time has passed: nothing visible yet
    target = world.model.solve(p).nodes_m
    after_tau = world.update(p, tau)
    lift = np.linalg.norm(target - rest.vertices_m, axis=1).max()
    gap = np.linalg.norm(target - after_tau.vertices_m, axis=1).max()
    assert gap == pytest.approx(lift * np.exp(-1.0), rel=0.05)  # first-order lag: e^-1 left after one tau
    done = world.update(p, 12 * tau)
    assert done.settled and world.solves == 1  # same pressures: no new solve


def test_small_pressure_noise_does_not_trigger_a_resolve(rig):
    world = VirtualWorld(rig)
    world.update(np.full(rig.k, 4.0), 0.0)
    n = world.solves
    world.update(np.full(rig.k, 4.0) + rig.simulation.resolve_threshold_kpa / 2, 0.1)
    assert world.solves == n


def test_rig_process_publishes_the_surface_and_answers_status(router, tmp_path, rig):
    link = tmp_path / "tty"
    proc = Proc(mannequin("sim", "--connect", router, "--link", str(link)), "sim", tmp_path)
    session = open_session(make_zenoh_config(ZenohConfig(connect=[router])))
    try:
        proc.wait_for(r"mannequin sim: ready", 60)
        assert link.is_symlink()
        keys = Keys(rig.name)
        sub = session.declare_subscriber(keys.sim_surface, zenoh.handlers.RingChannel(4))
        surface = wait_until(lambda: sub.try_recv(), 20, "a sim/surface sample")
        s = msg.decode(surface.payload.to_bytes(), msg.SimSurface)
        v = s.mesh.vertices.to_numpy()
        assert v.shape[1] == 3 and len(v) > 1000 and s.pressure_kpa == [0.0] * rig.k
        seqs = {s.seq}

        def more_surfaces():
            sample = sub.try_recv()
            if sample is not None:
                seqs.add(msg.decode(sample.payload.to_bytes(), msg.SimSurface).seq)
            return len(seqs) >= 5

        wait_until(more_surfaces, 10, "five surfaces")
        replies = list(session.get(keys.sim_status, timeout=10))
        status = msg.decode(replies[0].ok.payload.to_bytes(), msg.ServiceStatus)
        assert status.service == "sim" and status.info["link"] == str(link)
        sub.undeclare()
    finally:
        session.close()
        # one SIGTERM (stop() sends it): a second one that lands while the interpreter finalises meets the
        # default handler CPython restores there, and the process dies of it (-15) instead of exiting 0
        assert proc.stop() == 0, proc.output
    assert not link.exists()  # the emulator removes its link on the way out


def test_background_solves_give_the_same_world(rig):
    inline, background = VirtualWorld(rig), VirtualWorld(rig, background=True)
    try:
        p = np.array([0.0, 7.0, 3.0, 6.0])
        assert inline.update(p, 0.0).valid_s == 0.0  # solved at once: the shape holds now
        assert background.update(np.zeros(rig.k), 0.0).valid_s == 0.0
        # submits the solve; the visible shape stays where it was, and says since when it is stale
        assert background.update(p, 1.0).valid_s == 1.0
        assert background.update(p, 2.0).valid_s == 1.0
        wait_until(lambda: background.update(p, 2.0) and background.solves == 1, 60, "the background solve")
        a, b = inline.update(p, 100.0), background.update(p, 100.0)
        np.testing.assert_allclose(a.vertices_m, b.vertices_m, atol=1e-9)
        assert b.settled and background.failed_solves == 0 and b.valid_s == 100.0
    finally:
        background.close()


SCAN_NODES = 600  # a coarse skin: nine solves and scans stay cheap
SCAN_BIN_M = 0.01  # the scans are compared on a 10 mm grid in (x, y)
SCAN_BIN_POINTS = 5  # a bin with fewer points is left out (an outlier or the edge of a hole alone in it)
SCAN_KPA = 8.0
SCAN_MIN_RISE_M = 0.005  # the smallest chamber's mean lift over its footprint at SCAN_KPA is ~9 mm


def _heights(points_m: np.ndarray, rig) -> dict[tuple[int, int], float]:
    """Median z of the points in each (x, y) bin of SCAN_BIN_M over the RoI."""
    uv = rig.roi.to_uv(points_m)
    points_m = points_m[np.all((uv >= 0) & (uv <= 1), axis=1)]
    keys = np.floor(points_m[:, :2] / SCAN_BIN_M).astype(np.int64)
    order = np.lexsort((keys[:, 1], keys[:, 0]))
    keys, z = keys[order], points_m[order, 2]
    cut = np.flatnonzero(np.any(np.diff(keys, axis=0) != 0, axis=1)) + 1
    return {tuple(k): float(np.median(zz)) for k, zz in zip(keys[np.r_[0, cut]], np.split(z, cut))
            if len(zz) >= SCAN_BIN_POINTS}


@pytest.mark.parametrize("rig_file", ["sim.toml", "sim-9.toml"])
def test_the_virtual_scanner_sees_each_chamber_rise_over_its_own_footprint(rig_file):
    """The sim's visible surface (skin and core) ray-cast by the virtual scanner, one chamber inflated at a time:
    the scan rises most inside that chamber's footprint, so the scans tell every chamber of the rig apart."""
    from matplotlib.path import Path as PolygonPath

    from simulation.cli import core_in_view, surface_message
    from simulation.virtual_scanner import VirtualScanner
    from simulation.world import uv_domain

    base = load_rig(RIGS_DIR / rig_file)
    rig = msgspec.structs.replace(base, simulation=msgspec.structs.replace(base.simulation, nodes=SCAN_NODES))
    world = VirtualWorld(rig)
    scanner = VirtualScanner(rig.scanner)
    core = core_in_view(rig, world.model)
    settled_s = 20 * rig.simulation.settle_tau_s / rig.simulation.time_scale

    def scan(p, t_s):
        snap = world.update(p, t_s)
        assert snap.settled
        mesh = surface_message(0, snap, "skin+core", core).mesh
        return _heights(scanner.to_mannequin(scanner.scan(mesh.vertices.to_numpy(), mesh.triangles.to_numpy(),
                                                          frame=0)), rig)

    rest = scan(np.zeros(rig.k), 0.0)
    dom = uv_domain(rig)
    footprints = [PolygonPath(dom.to_xy(np.asarray(c.footprint_uv, np.float64))) for c in rig.chambers]
    try:
        for c, chamber in enumerate(rig.chambers):
            p = np.zeros(rig.k)
            p[c] = SCAN_KPA
            up = scan(p, (c + 1) * settled_s)
            common = sorted(set(rest) & set(up))
            centres = (np.array(common) + 0.5) * SCAN_BIN_M
            rise = np.array([up[b] - rest[b] for b in common])
            # mean rise of the scan over each chamber's footprint: highest over the inflated one's
            over = np.array([rise[f.contains_points(centres)].mean() for f in footprints])
            assert int(np.argmax(over)) == c, (chamber.name, dict(zip(rig.chamber_names, np.round(over * 1000, 1))))
            assert over[c] > SCAN_MIN_RISE_M, (chamber.name, over[c])
    finally:
        scanner.close()


def _workers(sim: psutil.Process) -> dict[str, int]:
    """The sim's multiprocessing children: its skin-model worker and the resource tracker."""
    out = {}
    for child in sim.children(recursive=True):
        try:
            argv = " ".join(child.cmdline())
        except psutil.Error:
            continue
        if "resource_tracker" in argv:
            out["resource tracker"] = child.pid
        elif "multiprocessing" in argv:
            out["skin worker"] = child.pid
    return out


def test_a_killed_sim_takes_its_skin_worker_and_resource_tracker_with_it(router, tmp_path):
    """A kill -9 of the sim ends its 224 MB skin worker and multiprocessing's resource tracker too."""
    link = tmp_path / "tty"
    proc = Proc(mannequin("sim", "--connect", router, "--link", str(link)), "sim-killed", tmp_path)
    try:
        proc.wait_for(r"mannequin sim: ready", 60)
        sim = psutil.Process(proc.popen.pid)
        workers = wait_until(lambda: w if len(w := _workers(sim)) == 2 else None, 60,
                             "the skin worker and the resource tracker")
        os.kill(sim.pid, signal.SIGKILL)  # the sim alone, not its process group
        proc.popen.wait(10)
        wait_until(lambda: not any(pid_alive(p) for p in workers.values()), 20,
                   f"the sim's workers {workers} to die with it")
    finally:
        if proc.popen.poll() is None:
            proc.signal(signal.SIGKILL)
        proc.stop()
        try:
            os.killpg(proc.popen.pid, signal.SIGKILL)  # the test failed: leave no orphan behind
        except ProcessLookupError:
            pass
