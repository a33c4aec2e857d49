"""The virtual rig's physical world, sans-I/O: true chamber pressures in, the visible skin out.

:class:`VirtualWorld` re-solves the skin equilibrium when a true pressure has moved (warm-started)
and lets the visible shape follow it with the settling lag, in simulated time. The rig process
(:mod:`simulation.cli`) feeds it the emulator's true pressures and publishes the result; tests drive
it directly with their own clock.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass

import msgspec
import numpy as np

from shared.config import RigConfig

from .skin import SkinSolveError
from .world import chamber_history_for, settling_for, skin_model_for

_WORKER_MODEL = None
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent_pid: int) -> None:
    """Linux: the kernel SIGKILLs this process when its parent dies (a ``kill -9`` of the sim included),
    so a worker never outlives the process it works for; exits at once if the parent is already gone."""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != parent_pid:  # the parent died before the prctl took effect
        os._exit(1)


def _worker_init(rig_json: bytes, parent_pid: int) -> None:
    global _WORKER_MODEL
    die_with_parent(parent_pid)
    _WORKER_MODEL = skin_model_for(msgspec.json.decode(rig_json, type=RigConfig))


def _worker_ready() -> bool:
    return True


def _worker_solve(pressure_kpa: np.ndarray):
    try:
        state = _WORKER_MODEL.solve(pressure_kpa, warm=True)
    except SkinSolveError as exc:
        return None, 0.0, str(exc)
    return state.nodes_m, state.solve_time_s, ""


@dataclass(frozen=True)
class WorldSnapshot:
    """What the world looks like at one instant."""

    sim_time_s: float
    vertices_m: np.ndarray  # visible skin nodes (N, 3), mannequin frame
    triangles: np.ndarray  # (M, 3) int32
    pressure_kpa: np.ndarray  # true pressures the equilibrium was solved for
    settled: bool  # visible shape within tolerance of the equilibrium
    # monotonic time up to which the visible shape held for the true pressures: while a re-solve is
    # pending the shape follows an equilibrium the pressures have left, so a scan of it is older than now
    valid_s: float = float("-inf")


class VirtualWorld:
    """Skin equilibrium + settling lag of one rig, advanced by the caller.

    ``background=True`` solves the equilibrium in a worker process: the rig process also runs the
    microcontroller emulator, whose reports must keep their period while a solve takes 0.1-0.5 s
    (in one process the solve starved the emulator's thread and the bridge saw stale reports).
    Meanwhile the visible shape keeps following the last equilibrium. The worker starts with the world
    (its skin model is built while the rig starts, not on the first pressure change) and dies with the
    process that started it (``die_with_parent``), however that one ends.
    """

    def __init__(self, rig: RigConfig, *, background: bool = False):
        self.rig = rig
        self.model = skin_model_for(rig)
        self.history = chamber_history_for(rig)  # the plant's hysteresis and drift, applied per re-solve
        self._pool: ProcessPoolExecutor | None = None
        self._pending: tuple[Future, np.ndarray, float] | None = None
        self._stale_since_s: float | None = None  # pressures left the solved-for ones (beyond the threshold)
        if background:
            self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_worker_init,
                                             initargs=(msgspec.json.encode(rig), os.getpid()))
            self._pool.submit(_worker_ready)  # starts the worker now (from this thread: its parent-death tie)
        self.settling = settling_for(rig, self.model)
        self.threshold_kpa = rig.simulation.resolve_threshold_kpa
        self._solved_for = np.zeros(rig.k)
        self._t_s = float("-inf")
        self.solves = 0
        self.failed_solves = 0
        self.last_solve_s = 0.0
        self.last_error = ""

    def update(self, pressure_kpa: np.ndarray, t_s: float) -> WorldSnapshot:
        """Take the true pressures at monotonic wall time ``t_s``; re-solve if they moved; advance the lag."""
        p = np.clip(np.asarray(pressure_kpa, dtype=np.float64), 0.0, None)  # below atmosphere the skin rests
        if self._pool is not None:
            self._update_background(p, t_s)
        elif np.max(np.abs(p - self._solved_for)) > self.threshold_kpa:
            try:
                state = self.model.solve(self._loaded(p), warm=True)
            except SkinSolveError as exc:  # keep the last equilibrium; the next change tries again
                self.failed_solves += 1
                self.last_error = str(exc)
            else:
                self.solves += 1
                self.last_solve_s = state.solve_time_s
                self._solved_for = p
                self.settling.set_target(state.nodes_m)
        if t_s >= self._t_s:
            self.settling.advance_to(t_s)
            self._t_s = t_s
        valid_s = self._t_s if self._stale_since_s is None else min(self._stale_since_s, self._t_s)
        return WorldSnapshot(self._t_s, self.settling.visible_m.copy(), self.model.triangles,
                             self._solved_for.copy(), bool(self.settling.settled()) and self._pending is None,
                             valid_s)

    def _update_background(self, p: np.ndarray, t_s: float) -> None:
        if self._pending is not None and self._pending[0].done():
            future, p_solved, asked_s = self._pending
            self._pending = None
            nodes, solve_s, error = future.result()
            if nodes is None:  # still stale: the next update asks again
                self.failed_solves += 1
                self.last_error = error
            else:
                self.solves += 1
                self.last_solve_s = solve_s
                self._solved_for = p_solved
                self.settling.set_target(nodes)
                # the new equilibrium is for the pressures of asked_s: if they moved on since, the shape is
                # stale from then (conservative), else it holds now
                self._stale_since_s = None if np.max(np.abs(p - p_solved)) <= self.threshold_kpa else asked_s
        if self._pending is None and np.max(np.abs(p - self._solved_for)) > self.threshold_kpa:
            if self._stale_since_s is None:
                self._stale_since_s = t_s
            self._pending = (self._pool.submit(_worker_solve, self._loaded(p)), p, t_s)

    def _loaded(self, p: np.ndarray) -> np.ndarray:
        """The pressures the chambers act with at this re-solve (the true ones through the plant's history)."""
        return p if self.history is None else self.history.apply(p)

    def close(self) -> None:
        """Stop the worker process, if any."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
