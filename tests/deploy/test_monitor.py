"""The monitor view renders from a recorded stream, shrugs off bad payloads, and runs live."""

from __future__ import annotations

import subprocess

import numpy as np

from deploy.monitor import MonitorModel, render_text, sparkline
from deploy.recording import LIVELINESS_ENCODING, McapRecorder, Record, read_records
from shared import messages as m
from shared.config import load_rig
from shared.keys import Keys
from shared.session import make_zenoh_config, open_session
from tests.support import Proc, mannequin, wait_until

RIG = load_rig()
KEYS = Keys(RIG.name)


def _state(i: int, measured, *, mode="active", faults=()):
    return m.BridgeState(seq=i, stamp_ns=i, mono_ns=i, mode=mode, measured_kpa=list(measured),
                         setpoint_kpa=[8.0, 4.0, 2.0, 1.0], duty=[0.25, 0.0, -0.5, 0.0], faults=list(faults))


def _cloud(seq: int) -> m.CloudFrame:
    pts = np.random.default_rng(seq).normal(size=(200, 3)).astype(np.float32)
    return m.CloudFrame(seq=seq, stamp_ns=seq, frame_id="mannequin", source="virtual", points=m.NDArray.from_numpy(pts))


def recorded_stream(tmp_path):
    """An MCAP recording of a short session: presence, 20 states, 10 clouds with 2 lost, a job, events, junk."""
    t0 = 1_700_000_000_000_000_000
    recs = [Record(KEYS.health(n), b"put", t0, encoding=LIVELINESS_ENCODING) for n in ("sim", "bridge", "scanner")]
    for i in range(20):
        measured = [8.0 * i / 19, 4.0 * i / 19, 2.0, 0.5]
        faults = ["overpressure:belly"] if i == 19 else []
        recs.append(Record(KEYS.bridge_state, m.encode(_state(i, measured, faults=faults)), t0 + i * 50_000_000))
    for j, seq in enumerate([0, 1, 2, 3, 5, 6, 7, 9, 10, 11]):  # 4 and 8 lost
        recs.append(Record(KEYS.scanner_cloud, m.encode(_cloud(seq)), t0 + j * 100_000_000 + 1))
    prog = m.JobProgress(job_id="job-7", stamp_ns=1, actuation=12, step=3, kind="broyden", a_kpa=[1.0] * 4,
                         D=0.0123, mean_err_mm=2.61, max_err_mm=8.4)
    recs.append(Record(KEYS.optimizer_progress, m.encode(prog), t0 + 900_000_000))
    recs.append(Record(KEYS.bridge_events, m.encode(m.Event(stamp_ns=1, service="bridge", kind="fault",
                                                           code="overpressure", message="belly above hard max",
                                                           severity="error")), t0 + 950_000_000))
    recs.append(Record(KEYS.bridge_state, b"\xc1 junk", t0 + 960_000_000))  # does not decode
    recs.append(Record(KEYS.health("scanner"), b"delete", t0 + 970_000_000, encoding=LIVELINESS_ENCODING))
    recs.sort(key=lambda r: r.log_time_ns)
    path = tmp_path / "session.mcap"
    with open(path, "wb") as f:
        rec = McapRecorder(f, KEYS)
        for r in recs:
            rec.add(r)
        rec.finish()
    return path


def feed_recording(model: MonitorModel, path) -> None:
    for r, _ in read_records(path):
        if r.encoding == LIVELINESS_ENCODING:
            model.liveliness(r.key, r.payload == b"put")
        else:
            model.feed(r.key, r.payload, r.log_time_ns / 1e9)


def test_sparkline_uses_a_fixed_scale():
    assert sparkline([0, 5, 10], 0, 10) == "▁▅█"
    assert sparkline([-3, 99], 0, 10) == "▁█"  # out of range values are pinned, not rescaled


def test_monitor_renders_from_a_recording(tmp_path):
    model = MonitorModel(RIG)
    feed_recording(model, recorded_stream(tmp_path))
    text = render_text(model, width=120)
    lines = text.splitlines()
    services = next(i for i, line in enumerate(lines) if "sim" in line and "optimizer" in line)
    header = lines[services]
    row = lines[services + 2]
    # sim and bridge up, scanner went away, optimizer never came
    marks = {name: row[header.index(name):header.index(name) + len(name) + 1] for name in
             ("sim", "bridge", "scanner", "optimizer")}
    assert "up" in marks["sim"] and "up" in marks["bridge"]
    assert "--" in marks["scanner"] and "--" in marks["optimizer"]
    assert "bridge: active, seq 19  faults: overpressure:belly" in text
    chest = next(line for line in lines if "chest" in line)
    c0 = RIG.chambers[0]
    assert "8.00" in chest and "+0.25" in chest and f"{c0.min_kpa:g}..{c0.max_kpa:g}" in chest
    assert sparkline(model.trend[0], c0.min_kpa, c0.hard_max_kpa) in chest  # the trend of the 20 states
    assert model.trend[0][0] < model.trend[0][-1]
    assert "10 frames, 2 dropped, 200 points (virtual)" in text
    assert "job-7 running: step 3, actuation 12 (broyden), D 0.0123, mean 2.61 mm, max 8.40 mm" in text
    assert "fault overpressure: belly above hard max" in text
    assert "bad payloads" in text and "BridgeState" in text  # named, counted, and the view goes on


def test_stale_state_and_a_finished_job(tmp_path):
    model = MonitorModel(RIG)
    model.feed(KEYS.bridge_state, m.encode(_state(1, [1, 2, 3, 4])), 100.0)
    res = m.JobResult(job_id="job-8", state="done", solver="hybrid", actuations=40, steps=9, mean_err_mm=2.3,
                      max_err_mm=8.0)
    model.feed(KEYS.optimizer_progress, m.encode(res), 101.0)
    text = render_text(model, now_s=105.0)
    assert "STALE 5.0 s" in text
    assert "job-8 done (hybrid): 9 steps, 40 actuations, mean 2.30 mm, max 8.00 mm" in text
    # a state of another rig's size is refused with the reason
    model.feed(KEYS.bridge_state, m.encode(m.BridgeState(seq=2, stamp_ns=0, mono_ns=0, mode="active",
                                                           measured_kpa=[1.0], setpoint_kpa=[1.0], duty=[0.0])), 106)
    assert model.state.seq == 1 and "1 chambers, rig 'sim' has 4" in model.last_error


def test_monitor_live_snapshot(router, tmp_path):
    # the snapshot is taken once a state and a frame have arrived (60 s is only the longest it may wait):
    # after a fixed 3 s it missed the stream when the subscriber's route took longer under load
    mon = Proc(mannequin("monitor", "--connect", router, "--mode", "client", "--snapshot-after", "60",
                         "--snapshot-when-streaming", "--foxglove", "0"), "monitor", tmp_path)
    try:
        _publish_until_exit(mon, router)
    finally:
        rc = mon.stop()
    assert rc == 0, mon.output
    assert "bridge: inactive" in mon.output and "3.50" in mon.output
    assert "Foxglove on ws://127.0.0.1:" in mon.output


def _publish_until_exit(mon: Proc, router: str) -> None:
    mon.wait_for(r"mannequin monitor: ready", 30)
    conf = make_zenoh_config(mode="client", connect=[router], listen=[])
    with open_session(conf) as s:
        pub = s.declare_publisher(KEYS.bridge_state)
        clouds = s.declare_publisher(KEYS.scanner_cloud)
        token = s.liveliness().declare_token(KEYS.health("bridge"))
        wait_until(lambda: pub.matching_status, 20, "the monitor's subscriber")
        i = 0
        while mon.popen.poll() is None:  # publish until the snapshot is taken
            pub.put(m.encode(_state(i, [3.5, 2.0, 1.0, 0.0], mode="inactive")))
            clouds.put(m.encode(_cloud(i)))
            i += 1
            try:
                mon.popen.wait(0.05)  # paces the stream; ends when the monitor has printed and exited
            except subprocess.TimeoutExpired:
                pass
        token.undeclare()
        clouds.undeclare()
        pub.undeclare()
