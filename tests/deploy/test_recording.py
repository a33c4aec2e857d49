"""Record → replay round trip across processes: same keys, same payload bytes, same order, timing scaled."""

from __future__ import annotations

import re
import time

import numpy as np
import zenoh

from deploy.recording import LIVELINESS_ENCODING, MESSAGE_ENCODING, read_records
from shared import messages as m
from shared.keys import Keys
from shared.session import ServiceSession, make_zenoh_config
from tests.support import Proc, mannequin, wait_until

KEYS = Keys("sim")
GAP_S = 0.1  # long enough that a receiver's scheduling jitter (tens of ms under load) is small beside it


def stream(n_states: int = 12) -> list[tuple[str, bytes, str]]:
    """A small, seeded, deterministic mix of what a running rig publishes: (key, payload, schema name)."""
    rng = np.random.default_rng(7)
    out = []
    for i in range(n_states):
        measured = rng.uniform(0, 10, 4).round(3).tolist()
        st = m.BridgeState(seq=i, stamp_ns=1_000 + i, mono_ns=i, mode="active", measured_kpa=measured,
                           setpoint_kpa=[5.0] * 4, duty=[0.1] * 4, faults=["overpressure:chest"] if i == 5 else [])
        out.append((KEYS.bridge_state, m.encode(st), "mannequin.BridgeState"))
        if i % 4 == 0:
            prog = m.JobProgress(job_id="j1", stamp_ns=i, actuation=i, step=i // 4, kind="probe", a_kpa=measured,
                                 D=1.0 / (i + 1), mean_err_mm=3.0, max_err_mm=9.0)
            out.append((KEYS.optimizer_progress, m.encode(prog), "mannequin.OptimizerUpdate"))
    pts = rng.normal(size=(500, 3)).astype(np.float32)
    cloud = m.CloudFrame(seq=1, stamp_ns=5, frame_id="mannequin", source="virtual", points=m.NDArray.from_numpy(pts))
    out.append((KEYS.scanner_cloud, m.encode(cloud), "mannequin.CloudFrame"))
    out.append((KEYS.bridge_events, m.encode(m.Event(stamp_ns=9, service="bridge", kind="fault", code="x")),
                "mannequin.Event"))
    out.append((KEYS.root + "/custom/raw", b"\x00not msgpack\xff", ""))  # unknown keys are kept as bytes
    return out


def foxglove_topics(path) -> set[str]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return {c.topic for c in make_reader(f).get_summary().channels.values() if c.topic.startswith("/foxglove/")}


def data(path):
    return [(r.key, r.payload, r.log_time_ns, name) for r, name in read_records(path) if r.encoding == MESSAGE_ENCODING]


def test_record_then_replay_round_trip(router, tmp_path):
    # Client mode: in peer mode (the rig default) a replay that starts publishing the moment it sees a
    # subscriber lost the stream in 1 of 3 runs here, while the two peers were still meeting directly.
    sent = stream()
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    procs = []

    def start(*args, name):
        procs.append(Proc(mannequin(*args), name, tmp_path))
        return procs[-1]

    try:
        rec1 = start("record", str(first), "--connect", router, "--mode", "client", "--count", str(len(sent)),
                     "--foxglove", name="record1")  # the Foxglove copies must not disturb the replay below
        fox = start("record", str(tmp_path / "fox.mcap"), "--connect", router, "--mode", "client", "--count",
                    str(len(sent)), "--foxglove-only", "--cloud-hz", "0", name="record-fox")
        rec1.wait_for(r"mannequin record: ready", 30)
        fox.wait_for(r"mannequin record: ready", 30)
        conf = make_zenoh_config(mode="client", connect=[router], listen=[])
        with ServiceSession("producer", KEYS, conf) as s:
            pubs = {k: s.track(s.session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK))
                    for k in {k for k, _, _ in sent}}
            wait_until(lambda: all(p.matching_status for p in pubs.values()), 20, "the recorder's subscriber")
            # a publisher matches once ANY subscriber is routed (seen: the stream sent while the second
            # recorder's was not, under load). Each recorder declares its data subscriber, then its
            # liveliness one on the same link: the router hands it our token only after both
            for rec in (rec1, fox):
                rec.wait_for(re.escape(f"mannequin record: {KEYS.health('producer')} appeared"), 20)
            t0 = time.monotonic()
            for i, (key, payload, _) in enumerate(sent):
                time.sleep(max(t0 + i * GAP_S - time.monotonic(), 0))  # a paced stream, not a wait on an outcome
                pubs[key].put(payload)
            assert rec1.popen.wait(30) == 0, rec1.output
            assert fox.popen.wait(30) == 0, fox.output
        got1 = data(first)
        # the Foxglove-only recorder wrote the Foxglove channels alone, nothing replay reads
        assert data(tmp_path / "fox.mcap") == [] and foxglove_topics(tmp_path / "fox.mcap") == foxglove_topics(first)
        assert foxglove_topics(first) >= {"/foxglove/" + KEYS.bridge_state, "/foxglove/" + KEYS.scanner_cloud}
        assert [(k, p) for k, p, _, _ in got1] == [(k, p) for k, p, _ in sent]
        assert [n for *_, n in got1] == [n for *_, n in sent]  # schema names
        # the producer's presence was recorded too
        assert any(r.encoding == LIVELINESS_ENCODING and r.key == KEYS.health("producer")
                   for r, _ in read_records(first))

        rec2 = start("record", str(second), "--connect", router, "--mode", "client", "--count", str(len(sent)),
                     name="record2")
        rec2.wait_for(r"mannequin record: ready", 30)
        replay = start("replay", str(first), "--connect", router, "--mode", "client", "--speed", "2",
                       "--wait-subscribers", "20", name="replay")
        assert replay.popen.wait(60) == 0, replay.output
        assert rec2.popen.wait(30) == 0, rec2.output
    finally:
        for p in procs:
            p.stop()
    got2 = data(second)
    assert [(k, p) for k, p, _, _ in got2] == [(k, p) for k, p, _ in sent]
    span1 = (got1[-1][2] - got1[0][2]) / 1e9
    span2 = (got2[-1][2] - got2[0][2]) / 1e9
    assert span1 >= GAP_S * (len(sent) - 1) * 0.9
    # at --speed 2 the replay keeps half the recorded gaps: it is never early (a first message received
    # late shortens the span by that delay, hence 0.8), and it is clearly faster than at speed 1 (a loaded
    # machine only makes it later: 0.75 of span1 leaves it 50 % of lateness before a speed-1 replay)
    assert 0.8 * span1 / 2 <= span2 <= 0.75 * span1, (span1, span2)


def test_recorder_stops_cleanly_on_sigterm_with_a_valid_file(router, tmp_path):
    out = tmp_path / "idle.mcap"
    rec = Proc(mannequin("record", str(out), "--connect", router), "record", tmp_path)
    rec.wait_for(r"mannequin record: ready", 30)
    assert rec.stop() == 0, rec.output
    assert "wrote 0 message(s)" in rec.output
    assert data(out) == []  # a readable, empty recording


def test_replay_rejects_a_file_that_is_not_mcap(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"definitely not an mcap file")
    proc = Proc(mannequin("replay", str(bad), "--connect", "tcp/127.0.0.1:9"), "replay-bad", tmp_path)
    assert proc.popen.wait(30) == 2
    proc.stop()
    (line,) = [x for x in proc.output.splitlines() if x.strip()]
    assert f"{bad}: not an MCAP file (expected a recording of `mannequin record`" in line, line


def test_replay_rejects_a_negative_speed(tmp_path):
    proc = Proc(mannequin("replay", "x.mcap", "--speed", "-1"), "replay-speed", tmp_path)
    assert proc.popen.wait(30) == 2
    proc.stop()
    assert "mannequin replay: --speed: must be at least 0" in proc.output


def test_as_rig_moves_only_keys_of_the_recorded_rig():
    from deploy.recording import _rekey

    lab = Keys("lab1")
    assert _rekey(KEYS.bridge_state, KEYS, lab) == lab.bridge_state
    assert _rekey(KEYS.health("sim"), KEYS, lab) == lab.health("sim")
    assert _rekey(Keys("other").bridge_state, KEYS, lab) == Keys("other").bridge_state
    assert _rekey(KEYS.bridge_state, KEYS, None) == KEYS.bridge_state


def test_replay_refuses_a_live_rig_unless_told(router, tmp_path):
    """A bridge's token on the router makes rig sim live: replay publishes nothing and names the flag; with
    --onto-live-rig it republishes; observers (a monitor) do not make a rig live."""
    from deploy.recording import McapRecorder, Record

    sent = stream()
    rec_path = tmp_path / "rec.mcap"
    with open(rec_path, "wb") as f:
        rec = McapRecorder(f, KEYS)
        for i, (key, payload, _) in enumerate(sent):
            rec.add(Record(key, payload, 1_000_000 + i * 1000))
        rec.add(Record(KEYS.health("bridge"), b"put", 999_000, encoding=LIVELINESS_ENCODING))
        rec.finish()
    conf = make_zenoh_config(mode="client", connect=[router], listen=[])
    got = []
    with ServiceSession("monitor", KEYS, conf) as watcher:
        watcher.track(watcher.session.declare_subscriber(KEYS.all, lambda s: got.append(str(s.key_expr))))
        argv = mannequin("replay", str(rec_path), "--connect", router, "--mode", "client", "--speed", "0")
        with ServiceSession("bridge", KEYS, conf):
            refused = Proc(argv, "replay-live", tmp_path)
            assert refused.popen.wait(60) == 1, refused.output
            refused.stop()
            (line,) = [x for x in refused.output.splitlines() if x.strip()]
            assert "refused: rig 'sim' is live (health tokens of bridge)" in line and "--onto-live-rig" in line, line
            assert got == []  # nothing went out on the rig's keys
            forced = Proc(argv + ["--onto-live-rig"], "replay-forced", tmp_path)
            assert forced.popen.wait(60) == 0, forced.output
            forced.stop()
            wait_until(lambda: len(got) >= len(sent), 20, "the forced replay's messages")
        # only the monitor is left: an observer, so the rig is not live
        quiet = Proc(argv, "replay-quiet", tmp_path)
        assert quiet.popen.wait(60) == 0, quiet.output
        quiet.stop()
