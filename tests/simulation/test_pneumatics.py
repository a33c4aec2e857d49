"""The emulator's pneumatics and firmware against a trace recorded with the numpy step of 7d4317d.

The float step must give the same physics the bridge's tuning, the closed-loop tests and the benchmarks
were measured on: the same true pressures (to 1e-9 kPa; in fact to the bit) and the very same bytes on the
wire (noisy counts, positions, limit switches, faults), for 4 chambers and for other chamber counts.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from simulation.pneumatics import PneumaticParams, Pneumatics
from tests.simulation.firmware_trace import K_VARIANTS, drive, rig_with_k

TRACE = Path(__file__).parent / "data" / "firmware_trace.npz"
TOLERANCE_KPA = 1e-9


@pytest.mark.parametrize("k", K_VARIANTS)
def test_the_firmware_replays_the_recorded_trace(k):
    want = np.load(TRACE)
    got = drive(rig_with_k(k))
    ref = want[f"k{k}_pressure_kpa"]
    assert got["pressure_kpa"].shape == ref.shape
    np.testing.assert_allclose(got["pressure_kpa"], ref, rtol=0, atol=TOLERANCE_KPA)
    assert str(got["output_sha256"]) == str(want[f"k{k}_output_sha256"]), "the firmware's bytes differ"
    # the trace exercises what the step has branches for: stall, both switches, below atmosphere
    assert ref.max() > 25.0 and ref.min() < -5.0


def test_limit_switches_stop_the_plunger_and_the_rigid_branch_below_atmosphere():
    pn = Pneumatics(3, PneumaticParams(home_fraction=0.5))
    for _ in range(2000):  # 4 s: far more than a full stroke at full speed
        pn.step([-1.0, 1.0, 0.0], 0.002)
    lo, hi = pn.limits()
    assert lo.tolist() == [True, False, False] and hi.tolist() == [False, True, False]
    assert pn.speed[0] == 0.0 and pn.speed[1] == 0.0
    assert pn.pressure_kpa[0] < 0.0 < pn.pressure_kpa[1] and pn.pressure_kpa[2] == 0.0
    # below atmosphere the chamber is rigid (its volume at atmosphere), above it grows with the pressure
    p = pn.params
    v = pn.volume_ml()
    assert v[0] == pytest.approx(p.dead_ml + p.syringe_ml + p.tube_ml + p.chamber_ml)
    assert v[1] == pytest.approx(p.dead_ml + p.tube_ml + p.chamber_ml + p.compliance_ml_per_kpa * pn.pressure_kpa[1])
    low, high = pn.extremes_kpa()
    assert low[0] <= pn.pressure_kpa[0] and high[1] >= pn.pressure_kpa[1] and low[2] == high[2] == 0.0
