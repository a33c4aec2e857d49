"""A finished job's memory is freed when its thread ends (``service.release_job``), not at some later full collection.

A job's objects are reference cycles (the solver is a generator bound to itself, matplotlib's figures):
in the soak the optimizer kept 10-55 MB per job because CPython's full collection, the only one that
frees them, ran rarely. The automatic collector is off during these tests, so what is freed is freed by
the job service's own end of a job. bench/job_memory.py measures the resident memory per job (and
the traced Python heap, too slow for the suite).
"""

import gc
import weakref

import matplotlib.figure
import numpy as np
import pytest

from optimizer_service.jobs import Job
from optimizer_service.runlog import JobSpec, RunFolder
from optimizer_service.service import release_job
from shared.config import load_rig
from tests.optimizer.analytic import AnalyticPlant, AnalyticSurface


@pytest.fixture(scope="module")
def rig():
    return load_rig()


@pytest.fixture(scope="module")
def target(rig):
    return AnalyticSurface(rig).mesh(np.array([6.0, 3.0, 5.0, 4.0]))


@pytest.fixture
def no_automatic_gc():
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        gc.enable()


def _job(rig, target, root, i):
    spec = JobSpec(job_id=f"mem-{i}", target_name="analytic", solver="hybrid", max_steps=1, pose_mode="fixed",
                   options={"max_actuations": 3})
    return Job(rig, spec, target, RunFolder.create(root, spec, rig, target), AnalyticPlant(rig, seed=i))


def _figures() -> int:
    return sum(isinstance(o, matplotlib.figure.Figure) for o in gc.get_objects())


def test_release_frees_the_solver_and_the_report_figures_and_keeps_the_status(rig, target, tmp_path, no_automatic_gc):
    job = _job(rig, target, tmp_path, 0)
    job.run()
    assert _figures() >= 3  # the report's closed figures wait for a full collection: the leak's mechanism
    status = job.status()
    solver = weakref.ref(job.solver)
    freed = release_job(job)
    assert freed > 1000 and solver() is None and _figures() == 0
    assert job.status() == status  # what `mannequin status` shows of the last job is unchanged
    assert status.actuations == 3 and status.state == "done"

