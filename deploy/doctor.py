"""``mannequin doctor``: check a lab machine before its first job; one line per check, pass or fail with the fix.

Checks, in order: Python and packages, the serial port (exists, permissions), the device (handshake,
channel count; through the running bridge's status when one answers, else by a handshake of its own),
pressure sensors zeroed (``--zero`` writes the offsets into the rig file), the scanner (rate and points
over the RoI), the Zenoh router reachable, TLS files readable, clocks (publishers' stamps against this
machine's), disk space for run folders. Exit 0 when every check passes (or is skipped with a reason),
1 when one fails, 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import os
import re
import shutil
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.cli import one_line_error
from shared.cliargs import writable_folder
from shared.config import RIG_HELP, RigConfig, load_rig
from shared.errors import MannequinError

MIN_PYTHON = (3, 11)
ZERO_TOL_KPA = 0.3  # a chamber at atmosphere reading more than this needs zeroing
SCANNER_RATE_SHARE = 0.5  # the scanner must deliver at least this share of [scanner] rate_hz
SCANNER_WINDOW_S = 3.0  # clouds are counted this long after the first
MIN_ROI_POINTS = 2000  # points inside the RoI per cloud
CLOCK_TOL_S = 0.25  # publisher stamp vs this machine's clock (latency included)
MIN_FREE_BYTES = 1 << 30  # free space where run folders go
PACKAGES = ("zenoh", "numpy", "scipy", "open3d", "serial", "msgspec", "cobs", "matplotlib")


@dataclass
class Check:
    name: str
    status: str  # PASS, FAIL, SKIP
    detail: str
    fix: str = ""

    def line(self) -> str:
        return f"{self.status:4} {self.name}: {self.detail}" + (f" -- fix: {self.fix}" if self.fix else "")


def passed(name, detail):
    return Check(name, "PASS", detail)


def failed(name, detail, fix):
    return Check(name, "FAIL", detail, fix)


def skipped(name, detail):
    return Check(name, "SKIP", detail)


# ----------------------------------------------------------------------------------------------------
# checks that need no service

def check_python() -> Check:
    v = sys.version_info
    if v[:2] < MIN_PYTHON:
        return failed("python", f"Python {v.major}.{v.minor} at {sys.executable}",
                      f"use Python {MIN_PYTHON[0]}.{MIN_PYTHON[1]} or newer (./run creates .venv with it)")
    return passed("python", f"Python {v.major}.{v.minor}.{v.micro} at {sys.executable}")


@functools.lru_cache(maxsize=1)
def _distributions() -> dict[str, list[str]]:
    """Import name → distributions; scanning every installed package takes ~0.5 s, so once per run."""
    from importlib import metadata

    return metadata.packages_distributions()


def _version(module_name: str, module) -> str:
    from importlib import metadata

    for dist in _distributions().get(module_name, []):
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return getattr(module, "__version__", "?")


def check_packages(rig: RigConfig) -> Check:
    names = list(PACKAGES) + (["pyrealsense2"] if rig.scanner.source == "realsense" else [])
    missing, versions = [], []
    for name in names:
        try:
            mod = importlib.import_module(name)
        except Exception as exc:  # ImportError, or a wheel that fails to load its shared libraries
            missing.append(f"{name} ({exc.__class__.__name__}: {exc})")
            continue
        versions.append(f"{name} {_version(name, mod)}")
    if missing:
        extra = "[realsense]" if any(m.startswith("pyrealsense2") for m in missing) else ""
        return failed("packages", "cannot import " + "; ".join(missing),
                      f"./run installs them (or: .venv/bin/pip install -e '.{extra}')")
    return passed("packages", ", ".join(versions))


def _local_port(rig: RigConfig) -> Path | None:
    port = rig.serial.port
    return None if "://" in port else Path(port)


def check_serial_port(rig: RigConfig) -> Check:
    port = _local_port(rig)
    if port is None:
        return skipped("serial port", f"{rig.serial.port} is a pyserial URL (no device file to check)")
    if not port.exists():
        what = "the emulator's pty link" if rig.rig.virtual else "the board's device"
        fix = ("start the virtual rig (mannequin up, or mannequin sim)" if rig.rig.virtual else
               "plug the board in, or set [serial] port to its device (ls /dev/ttyACM* /dev/ttyUSB*)")
        return failed("serial port", f"{port} does not exist ({what}, [serial] port)", fix)
    real = port.resolve()
    if not os.access(real, os.R_OK | os.W_OK):
        st = real.stat()
        try:
            import grp

            group = grp.getgrgid(st.st_gid).gr_name
        except (KeyError, ImportError):
            group = str(st.st_gid)
        return failed("serial port", f"{real} is not readable and writable by this user (group {group})",
                      f"sudo usermod -aG {group} $USER, then log in again")
    return passed("serial port", f"{port}" + (f" -> {real}" if real != port else "") + " readable and writable")


def _endpoints(rig: RigConfig, args) -> list[str]:
    return list(args.connect or rig.zenoh.connect)


def check_router(rig: RigConfig, args) -> Check:
    eps = _endpoints(rig, args)
    if not eps:
        return skipped("zenoh router", "no [zenoh] connect endpoints (peers only)")
    bad, good = [], []
    for ep in eps:
        m = re.match(r"^(tcp|tls|quic|udp)/(\[[^\]]+\]|[^:]+):(\d+)", ep)
        if m is None or m.group(1) in ("udp", "quic"):
            good.append(f"{ep} (not checked)")
            continue
        host = m.group(2).strip("[]")
        try:
            with socket.create_connection((host, int(m.group(3))), timeout=1.0):
                good.append(ep)
        except OSError as exc:
            bad.append(f"{ep} ({exc.strerror or exc})")
    if bad:
        return failed("zenoh router", "cannot reach " + ", ".join(bad),
                      "start the router (mannequin router, or mannequin up) or fix [zenoh] connect")
    return passed("zenoh router", "reachable: " + ", ".join(good))


_TLS_KEYS = re.compile(r'"?(\w*(?:certificate|private_key|root_ca)\w*)"?\s*:\s*"([^"]+)"')


def check_tls(rig: RigConfig, args) -> Check:
    cfg = args.zenoh_config or rig.zenoh.config
    if not cfg:
        return skipped("tls files", "no Zenoh config file (plain TCP)")
    path = Path(cfg) if args.zenoh_config else rig.resolve(cfg)
    try:
        text = path.read_text()
    except OSError as exc:
        return failed("tls files", f"cannot read the Zenoh config {path}: {exc.strerror or exc}",
                      "fix [zenoh] config / --zenoh-config")
    files = [(k, Path(v) if Path(v).is_absolute() else path.parent / v) for k, v in _TLS_KEYS.findall(text)]
    if not files:
        return skipped("tls files", f"{path.name} names no certificate or key")
    bad = [f"{k} {p}" for k, p in files if not os.access(p, os.R_OK)]
    if bad:
        return failed("tls files", "not readable: " + ", ".join(bad),
                      "check the paths in the Zenoh config and their permissions (deploy/tls/make-test-ca.sh makes a test CA)")
    return passed("tls files", f"{len(files)} readable ({', '.join(k for k, _ in files)})")


def check_disk(rig: RigConfig) -> Check:
    run_dir = rig.runs_dir(rig.jobs.run_dir)
    # a real file, not os.access: the permission bits say yes to root on a read-only mount or under /proc
    if why := writable_folder(run_dir):
        return failed("disk", f"cannot write run folders under {run_dir} ({why})",
                      "set [jobs] run_dir to a writable folder" + ("" if rig.jobs.run_dir else " or XDG_DATA_HOME"))
    probe = run_dir
    while not probe.exists():  # reachable: writable_folder walked the same way
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if free < MIN_FREE_BYTES:
        return failed("disk", f"{free / 2**30:.2f} GiB free under {run_dir}", "free space or move [jobs] run_dir")
    return passed("disk", f"{free / 2**30:.1f} GiB free for run folders under {run_dir}")


# ----------------------------------------------------------------------------------------------------
# checks through the bus, or the device directly

@dataclass
class DeviceReading:
    pressures_kpa: np.ndarray | None  # mean over the sampling window
    counts: np.ndarray | None  # the same as raw sensor counts (the rig's calibration inverted)
    setpoint_kpa: np.ndarray | None
    mode: str
    stamps_s: list[float]  # publisher stamp minus receive time, seconds


def _counts(rig: RigConfig, kpa: np.ndarray) -> np.ndarray:
    off = np.array([c.sensor.offset_counts for c in rig.chambers])
    gain = np.array([c.sensor.kpa_per_count for c in rig.chambers])
    return kpa / gain + off


def _bridge_status(session, keys, timeout_s):
    """The running bridge's ServiceStatus; None if no bridge is present, False if one is but does not answer.

    Presence comes from the bridge's health token: a status query sent by a session opened a moment ago
    can come back empty at once (no route yet), which must not be taken for an absent bridge.
    """
    from shared import messages as m
    from shared.session import ServiceAbsent, query_until_routed, services_present

    try:
        reply = query_until_routed(session, keys.bridge_status, timeout_s=timeout_s,
                                   present=lambda: "bridge" in services_present(session, keys, 1.0))
    except ServiceAbsent:
        return None
    if reply is None or reply.ok is None:
        return False
    return m.decode(reply.ok.payload.to_bytes(), m.ServiceStatus)


def _device_via_bridge(rig, session, keys, timeout_s) -> tuple[Check, DeviceReading] | None:
    """The device as the running bridge sees it; None when no bridge is present."""
    import zenoh

    from shared import messages as m

    status = _bridge_status(session, keys, timeout_s)
    if status is None:
        return None
    if status is False:  # the port belongs to that bridge: no handshake of our own
        return failed("device", f"a bridge is present on rig {rig.name!r} but did not answer on {keys.bridge_status} "
                                f"within {timeout_s:g} s", "check the bridge's log, or restart it"), \
            DeviceReading(None, None, None, "unknown", [])
    sub = session.declare_subscriber(keys.bridge_state, zenoh.handlers.FifoChannel(256))
    states, skews = [], []
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end:
        s = sub.try_recv()
        if s is None:
            time.sleep(0.01)
            continue
        st = m.decode(s.payload.to_bytes(), m.BridgeState)
        states.append(st)
        skews.append((st.stamp_ns - time.time_ns()) * 1e-9)
    sub.undeclare()
    info = status.info
    fw, mode = info.get("firmware"), info.get("mode", "?")
    reading = DeviceReading(None, None, None, mode, skews)
    if states:
        kpa = np.mean([s.measured_kpa for s in states], axis=0)
        reading = DeviceReading(kpa, _counts(rig, kpa), np.asarray(states[-1].setpoint_kpa), mode, skews)
    faults = dict(info.get("faults", {}))
    if info.get("waiting"):  # no fault while the port has never opened: what it waits for says why
        faults["waiting"] = info["waiting"]
    return _device_check(rig, fw, mode, faults, "the running bridge",
                         (info.get("link") or {}).get("board_address")), reading


def _device_check(rig, fw, mode, faults, via, board_address=None) -> Check:
    top = max(c.channel for c in rig.chambers)
    dev = rig.serial.device
    if fw is None:
        why = "; ".join(f"{k}: {v}" for k, v in faults.items()) or f"mode {mode}"
        if "exclusively lock" in why:  # the bridge's transport opens the port exclusively
            return failed("device", f"{rig.serial.port} is held by another process ({via}: {why})",
                          f"a bridge not on this Zenoh network? stop it (fuser -v {rig.serial.port} names it), or "
                          "point the doctor at its router (--connect) to ask that bridge instead")
        return failed("device", f"{dev} on {rig.serial.port} did not answer the handshake ({via}: {why})",
                      "check the cable, the baud rate ([serial] baud) and that the firmware is flashed")
    if fw["n_channels"] <= top:
        return failed("device", f"{dev} reports {fw['n_channels']} channels, the rig uses channel {top}",
                      "fix the chambers' channel numbers in the rig file, or flash the firmware for more channels")
    who = (f"board address {board_address:02d}" if dev == "openpneu" and board_address is not None
           else f"firmware {fw.get('firmware_version', '?')}")
    return passed("device", f"{dev} on {rig.serial.port}: {who}, {fw['n_channels']} channels, mode {mode} ({via})")


def _device_direct(rig, timeout_s) -> tuple[Check, DeviceReading]:
    """No bridge on the bus: do the bridge's own handshake on the port for a moment (motors stay off)."""
    from firmware_bridge.bridge import Bridge

    states = []
    bridge = Bridge(rig, on_state=states.append).start()
    try:
        deadline = time.monotonic() + timeout_s
        # inactive and measured: until its first sensor report the bridge publishes 0 kPa (display only), which
        # an average must not take in (a board polled channel by channel reports after its handshake)
        while time.monotonic() < deadline and (bridge.supervisor.mode != "inactive" or bridge.measured is None):
            time.sleep(0.02)
        n = len(states)
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            time.sleep(0.02)
        status = bridge.status()
    finally:
        bridge.stop()
    mode = status["mode"]
    fw = status["firmware"]
    reading = DeviceReading(None, None, None, mode, [])
    window = states[n:]
    if fw is not None and window and mode == "inactive":
        kpa = np.mean([s.measured_kpa for s in window], axis=0)
        reading = DeviceReading(kpa, _counts(rig, kpa), np.zeros(rig.k), mode, [])
    faults = dict(status["faults"])
    if status["link"].get("last_error"):  # the link_lost fault may carry the text of its first tick, before the
        faults["link_error"] = status["link"]["last_error"]  # port was tried ("not open"): the open's own error
    return _device_check(rig, fw, mode, faults, "a handshake of our own",
                         status["link"].get("board_address")), reading


def check_zero(rig: RigConfig, reading: DeviceReading) -> Check:
    if reading.pressures_kpa is None:
        return skipped("sensors zeroed", f"no pressure readings from the device (mode {reading.mode})")
    if reading.setpoint_kpa is not None and np.any(reading.setpoint_kpa != 0):
        return skipped("sensors zeroed", f"not checked: the chambers hold a setpoint {reading.setpoint_kpa.tolist()} kPa")
    worst = int(np.argmax(np.abs(reading.pressures_kpa)))
    p = reading.pressures_kpa
    text = ", ".join(f"{c.name} {x:+.2f}" for c, x in zip(rig.chambers, p))
    if abs(p[worst]) > ZERO_TOL_KPA:
        return failed("sensors zeroed", f"at zero setpoint the chambers read {text} kPa "
                      f"({rig.chambers[worst].name} beyond ±{ZERO_TOL_KPA} kPa)",
                      "vent the chambers (or open them to the air), then mannequin doctor --zero")
    return passed("sensors zeroed", f"at zero setpoint: {text} kPa (within ±{ZERO_TOL_KPA})")


def write_offsets(rig_path: Path, rig: RigConfig, offsets: np.ndarray) -> Path:
    """Set every chamber's ``[chambers.sensor] offset_counts`` in the rig file (a .bak copy is kept)."""
    from shared.config import parse_rig

    text = rig_path.read_text()
    parts = re.split(r"(?m)^(?=\[\[chambers\]\]\s*$)", text)
    if len(parts) - 1 != rig.k:
        raise MannequinError(f"{rig_path}: expected {rig.k} [[chambers]] tables to write offsets into, found "
                             f"{len(parts) - 1}")
    out = [parts[0]]
    for part, off in zip(parts[1:], offsets):
        value = f"offset_counts = {float(off):.2f}"
        m = re.search(r"(?m)^(?!\[\[chambers\]\])\[(?!chambers\.)", part)  # the next table that is not ours
        own, rest = (part[:m.start()], part[m.start():]) if m else (part, "")
        if re.search(r"(?m)^\[chambers\.sensor\]\s*$", own):
            if re.search(r"(?m)^offset_counts\s*=.*$", own):
                own = re.sub(r"(?m)^offset_counts\s*=.*$", value, own, count=1)
            else:
                own = re.sub(r"(?m)^(\[chambers\.sensor\]\s*)$", r"\1\n" + value, own, count=1)
        else:
            own = own.rstrip("\n") + f"\n\n[chambers.sensor]\n{value}\n" + ("\n" if rest else "")
        out.append(own + rest)
    new = "".join(out)
    check = parse_rig(new, source=str(rig_path), base_dir=rig_path.parent)
    got = [c.sensor.offset_counts for c in check.chambers]
    if not np.allclose(got, np.round(offsets, 2)):
        raise MannequinError(f"{rig_path}: the offsets did not land where expected; file left unchanged")
    backup = rig_path.with_suffix(rig_path.suffix + ".bak")
    shutil.copy2(rig_path, backup)
    rig_path.write_text(new)
    return backup


def zero_sensors(rig_path: Path, rig: RigConfig, reading: DeviceReading) -> Check:
    if reading.counts is None:
        return failed("zero", "no pressure readings to zero from", "get the device check passing first")
    if reading.setpoint_kpa is not None and np.any(reading.setpoint_kpa != 0):
        return failed("zero", f"the chambers hold a setpoint {reading.setpoint_kpa.tolist()} kPa",
                      "vent them (mannequin vent) and open them to the air before zeroing")
    try:
        backup = write_offsets(rig_path, rig, reading.counts)
    except (MannequinError, OSError) as exc:
        return failed("zero", str(exc), "check that the rig file is writable")
    return passed("zero", f"offsets {np.round(reading.counts, 2).tolist()} counts written to {rig_path} "
                          f"(old file: {backup.name}); restart the bridge to use them")


def check_scanner(rig, session, keys, timeout_s) -> Check:
    import zenoh

    from shared import messages as m

    sub = session.declare_subscriber(keys.scanner_cloud, zenoh.handlers.RingChannel(4))
    times, counts = [], []
    (x0, x1), (y0, y1) = rig.roi.x_range_m, rig.roi.y_range_m
    t_first_deadline = time.monotonic() + timeout_s
    t_end = None
    while True:
        now = time.monotonic()
        if (t_end is None and now > t_first_deadline) or (t_end is not None and now > t_end):
            break
        s = sub.try_recv()
        if s is None:
            time.sleep(0.005)
            continue
        frame = m.decode(s.payload.to_bytes(), m.CloudFrame)
        times.append(time.monotonic())
        p = frame.points_np()
        if frame.frame_id == "mannequin":
            counts.append(int(np.count_nonzero((p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1))))
        else:
            counts.append(len(p))
        if t_end is None:
            t_end = times[0] + SCANNER_WINDOW_S
    sub.undeclare()
    if not times:
        why = _scanner_trouble(session, keys)
        if why:
            return failed("scanner", f"no cloud on {keys.scanner_cloud} within {timeout_s:g} s; the scanner "
                                     f"service answers: {why}", "fix what it names in [scanner] (or plug the camera in)")
        return failed("scanner", f"no cloud on {keys.scanner_cloud} within {timeout_s:g} s and no scanner service "
                                 "answers", "start the scanner service (mannequin scanner, or mannequin up)")
    rate = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else 0.0
    want = rig.scanner.rate_hz * SCANNER_RATE_SHARE
    pts = int(np.median(counts))
    detail = f"{rate:.1f} Hz (rig: {rig.scanner.rate_hz:g} Hz), median {pts} points in the RoI over {len(times)} clouds"
    if rate < want:
        return failed("scanner", detail, "the scanner delivers too slowly: check its log, the CPU load and "
                                         "[scanner] voxel_m / max_points")
    if pts < MIN_ROI_POINTS:
        return failed("scanner", detail, f"fewer than {MIN_ROI_POINTS} points over the RoI: check the scanner's "
                                         "aim, [scanner] extrinsic (mannequin scanner-calibrate) and the crop box")
    return passed("scanner", detail)


def _scanner_trouble(session, keys) -> str:
    """The scanner service's own account of why it delivers nothing ("" if none answers)."""
    from scanner_service.client import status
    from shared.errors import ServiceUnavailable

    try:
        info = status(session, keys, 3.0).info
    except ServiceUnavailable:
        return ""
    return f"source {info.get('source', '?')} {info.get('state', '?')}, last error: {info.get('last_error') or 'none'}"


def check_clock(reading: DeviceReading | None) -> Check:
    if reading is None or not reading.stamps_s:
        return skipped("clock", "no stamped messages from another process to compare with")
    skew = float(np.median(reading.stamps_s))
    detail = f"bridge stamps are {skew * 1000:+.1f} ms from this machine's clock (median of {len(reading.stamps_s)})"
    if abs(skew) > CLOCK_TOL_S:
        return failed("clock", detail, "synchronise the machines' clocks (chrony or systemd-timesyncd against "
                                       "the same NTP server)")
    return passed("clock", detail)


# ----------------------------------------------------------------------------------------------------

def run_checks(rig: RigConfig, rig_path: Path, args, out=print) -> list[Check]:
    """Every check in order; each result is printed as it comes."""
    from shared.keys import Keys
    from shared.session import make_zenoh_config, open_session

    results: list[Check] = []

    def add(c: Check) -> Check:
        results.append(c)
        out(c.line())
        return c

    add(check_python())
    add(check_packages(rig))
    router = check_router(rig, args)
    add(check_serial_port(rig))
    keys = Keys(rig.name)
    session = None
    if router.status != "FAIL":
        try:
            conf = make_zenoh_config(rig.zenoh, config_file=args.zenoh_config, mode=args.mode, connect=args.connect,
                                     base_dir=rig.base_dir or None)
            session = open_session(conf)
        except MannequinError as exc:
            router = failed("zenoh router", f"cannot open a session: {exc}", "check [zenoh] and the router's log")
    add(router)
    try:
        found = _device_via_bridge(rig, session, keys, args.timeout) if session is not None else None
        if found is None:
            port = _local_port(rig)
            if port is not None and not port.exists():
                device = failed("device", f"no bridge answers on {keys.bridge_status} and {port} does not exist",
                                "start the bridge (mannequin up) or connect the board")
                reading = DeviceReading(None, None, None, "missing", [])
            else:
                device, reading = _device_direct(rig, args.timeout)
        else:
            device, reading = found
        add(device)
        add(zero_sensors(rig_path, rig, reading) if args.zero else check_zero(rig, reading))
        if session is not None:
            add(check_scanner(rig, session, keys, args.timeout))
        else:
            add(failed("scanner", "not checked: no Zenoh session", "get the router check passing first"))
        add(check_tls(rig, args))
        add(check_clock(reading))
        add(check_disk(rig))
    finally:
        if session is not None:
            session.close()
    return results


class _Parser(argparse.ArgumentParser):
    error = one_line_error  # one line, exit 2, also when main() is called without the dispatcher


def build_parser() -> argparse.ArgumentParser:
    from shared.session import add_zenoh_arguments

    p = _Parser(prog="mannequin doctor", description=__doc__.split("\n\n")[0])
    p.add_argument("--rig", metavar="FILE", help=RIG_HELP)
    p.add_argument("--zero", action="store_true",
                   help="take the chambers' readings at atmosphere as the sensor offsets and write them into the rig file")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the device and the scanner (default 5)")
    add_zenoh_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if not 0.5 <= args.timeout <= 120:
            raise MannequinError(f"--timeout {args.timeout} is outside 0.5..120 s")
        from shared.config import DEFAULT_RIG

        rig_path = Path(args.rig) if args.rig else DEFAULT_RIG
        rig = load_rig(rig_path)
    except MannequinError as exc:
        print(f"mannequin doctor: {exc}", file=sys.stderr)
        return 2
    results = run_checks(rig, rig_path, args)
    bad = [c.name for c in results if c.status == "FAIL"]
    print(f"mannequin doctor: {len(results) - len(bad)} of {len(results)} checks passed or skipped"
          + (f"; failed: {', '.join(bad)}" if bad else ""))
    return 1 if bad else 0
