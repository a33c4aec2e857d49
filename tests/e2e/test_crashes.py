"""Crashes and faults mid-job on the whole system over Zenoh (separate processes on localhost): a kill -9
of the bridge, a silent microcontroller (the optimizer's kill -9 and resume: test_resume.py). The stack and
the helpers are those of test_end_to_end.py (tests/e2e/conftest.py).
"""

from __future__ import annotations

import signal
import time

import pytest

from optimizer_service.runlog import RunFolder
from shared import messages as msg
from shared.config import load_rig
from tests.e2e.stack import OPEN, ask, submit
from tests.support import wait_until

pytestmark = pytest.mark.slow


def test_bridge_kill_9_mid_job_pauses_reapplies_the_actuation_and_continues(stack, client, keys, progress):
    """Issue 18.4: the job notices the bridge's absence and return, re-applies and re-settles, and says so."""
    events = client.declare_subscriber(keys.optimizer_events)
    try:
        reply = submit(client, keys, max_steps=1, initial_kpa=OPEN, options={"max_actuations": 4})
        assert reply.ok, reply.reason
        job_id = reply.job.job_id
        wait_until(lambda: progress.actuations(job_id) >= 2, 200, "two actuations")
        stack.kill("bridge")
        wait_until(lambda: "waiting for the bridge" in ask(client, keys, msg.JobStatusQuery(job_id=job_id)).job.message,
                   60, "the job to report that it waits for the bridge")
        assert progress.result(job_id) is None  # paused, not failed
        stack.start("bridge")
        res = wait_until(lambda: progress.result(job_id), 300, "the job's result after the bridge came back")
        assert res.state == "done" and res.actuations == 4, res.reason
        log = (RunFolder(res.run_dir).path / "events.log").read_text()
        assert "bridge back" in log and "re-applying" in log and "re-settled: resumed" in log, log
        notes = []
        while (sample := events.try_recv()) is not None:
            notes.append(msg.decode(sample.payload.to_bytes(), msg.Event).message)
        assert any("waiting for the bridge" in n and job_id in n for n in notes), notes
        assert res.rest.startswith("vented"), res.rest
    finally:
        events.undeclare()


def test_a_fault_mid_job_is_waited_out_and_the_job_ends_done_and_vented(stack, client, keys, progress):
    """Issue 25.1 (was 17.1's failed job): the microcontroller goes silent while an actuation settles (stale
    reports: a fault that clears by itself); the job waits for it, re-applies the actuation once it is back,
    and ends done, vented."""
    rig = load_rig(stack.rig_path)
    seen = []  # (setpoint, faults) of every bridge state
    states = client.declare_subscriber(keys.bridge_state, lambda s: seen.append(
        (lambda st: (st.setpoint_kpa, st.faults))(msg.decode(s.payload.to_bytes(), msg.BridgeState))))
    try:
        reply = submit(client, keys, max_steps=1, initial_kpa=OPEN, options={"max_actuations": 4})
        assert reply.ok, reply.reason
        job_id = reply.job.job_id
        wait_until(lambda: progress.actuations(job_id) >= 2, 200, "two actuations")
        second = seen[-1][0]
        wait_until(lambda: seen[-1][0] != second, 200, "the third actuation's setpoint")
        sim = stack.procs["sim"]
        sim.signal(signal.SIGSTOP)  # the emulated microcontroller (and the skin) freeze: the bridge faults
        try:
            wait_until(lambda: "stale_reports" in seen[-1][1], 30, "the bridge's stale-report fault")
            # the job notices at once while it settles; while it scans, the frozen skin stops the scanner first
            wait_until(lambda: any(w in ask(client, keys, msg.JobStatusQuery(job_id=job_id)).job.message
                                   for w in ("waiting for it to clear", "waiting for the scanner")), 90,
                       "the job to wait for the bridge or the scanner")
            assert progress.result(job_id) is None  # paused, not failed
        finally:
            sim.signal(signal.SIGCONT)
        res = wait_until(lambda: progress.result(job_id), 300, "the job's result once the microcontroller is back")
        assert res.state == "done" and res.actuations == 4, res.reason
        assert res.rest.startswith("vented"), res.rest
        log = (RunFolder(res.run_dir).path / "events.log").read_text()
        assert "stale_reports: no sensor report for" in log and "redo 1 of" in log, log
    finally:
        states.undeclare()
    sub = client.declare_subscriber(keys.bridge_state)
    try:
        state = msg.decode(sub.recv().payload.to_bytes(), msg.BridgeState)
    finally:
        sub.undeclare()
    assert max(state.measured_kpa) <= rig.jobs.rest_tol_kpa, state.measured_kpa
    assert RunFolder(res.run_dir).result()["rest"] == res.rest
    # the finished job's state is released (service.release_job), its status is still answered
    st = wait_until(lambda: ask(client, keys, msg.JobStatusQuery(job_id=job_id)).job, 10, "the job's status")
    assert st.state == "done" and st.actuations == res.actuations and st.steps == res.steps, st
