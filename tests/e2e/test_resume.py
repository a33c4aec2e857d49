"""A kill -9 of the optimizer mid-job, then a resume (what ``mannequin resume`` sends): the job replays its run
folder's log and carries on without repeating a finished actuation, for the paper's hybrid and for the
residual solvers (the model solver replays its plans from the saved rig). Separate processes over Zenoh on
localhost; the module's own stack (tests/e2e/conftest.py), so it runs beside test_crashes.py.
"""

from __future__ import annotations

import pytest

from optimizer_service.runlog import RunFolder
from shared import messages as msg
from tests.e2e.stack import OPEN, ask, submit
from tests.support import wait_until

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("solver, killed_after, limits", [
    ("hybrid", 3, {"max_steps": 1}),  # killed inside its first GDS step, between probes
    ("model", 1, {"options": {"max_actuations": 8}}),
    ("lm", 1, {"options": {"max_actuations": 4}}),  # lm spends its whole budget: 4 still goes on after the replay
])
def test_kill_9_mid_job_then_resume_repeats_no_finished_actuation(stack, client, keys, progress, solver,
                                                                  killed_after, limits):
    reply = submit(client, keys, solver=solver, initial_kpa=OPEN, **limits)
    assert reply.ok, reply.reason
    job_id = reply.job.job_id
    wait_until(lambda: progress.actuations(job_id) >= killed_after, 300, f"{killed_after} actuation(s)")
    stack.kill("optimizer")
    run = RunFolder(reply.job.run_dir)
    logged = len(run.actuations())
    assert logged >= killed_after and run.result() is None  # a complete record up to the last actuation

    stack.start("optimizer")
    resumed = ask(client, keys, msg.JobResume(run_dir=str(run.path)))
    assert resumed.ok, resumed.reason
    res = wait_until(lambda: progress.result(job_id), 400, "the resumed job's result")
    assert res.state == "done", res.reason
    assert res.solver == solver
    done = RunFolder(run.path)
    lines = done.actuations()  # numbered 1..n without gaps or repeats (the reader checks)
    assert len(lines) == res.actuations >= logged
    assert res.actuations > logged or solver != "hybrid"  # killed mid-step, the hybrid has more to do
    assert done.result()["replayed_actuations"] == logged
    # the actuations after the crash were new ones: progress after the restart starts at logged + 1
    after = [p.actuation for p in progress.of(job_id) if isinstance(p, msg.JobProgress)][-(res.actuations - logged):]
    assert after == list(range(logged + 1, res.actuations + 1)) or res.actuations == logged
