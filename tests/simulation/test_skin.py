"""Physical sanity of the skin model on a coarse mesh."""

from pathlib import Path

import numpy as np
import pytest

from simulation.mannequin import BODIES_DIR, PatchSpec, build_mannequin
from simulation.skin import (
    SkinModel,
    SkinParams,
    SkinSolveError,
    off_diagonal_share,
    region_displacement_m,
    region_jacobian,
    signed_gap_to_core_m,
    skin_surface_mesh,
    target_beyond_skin,
)

LIMITS_KPA = np.full(4, 10.0)  # recommended default max_kpa per chamber


@pytest.fixture(scope="module")
def mannequin():
    return build_mannequin(patch=PatchSpec(n_nodes=700))


@pytest.fixture()
def model(mannequin):
    return SkinModel(mannequin, SkinParams())


def test_zero_pressure_gives_back_the_core(model):
    st = model.solve(np.zeros(4), warm=False)
    assert st.converged
    np.testing.assert_allclose(st.nodes_m, model.rest_nodes_m, atol=1e-9)
    # Below the opening pressure the skin stays on the core.
    st = model.solve(np.full(4, 1.0), warm=True)
    assert st.max_displacement_m < 1e-6


def test_gradient_and_tangent_match_finite_differences(model):
    rng = np.random.default_rng(1)
    free = ~model.mannequin.bonded
    # Small perturbations: a nearly inverted element has a huge energy and swamps the difference quotient.
    x = model.rest_nodes_m + rng.normal(scale=0.0015, size=model.rest_nodes_m.shape) * free[:, None]
    p_tri = model.triangle_pressures_kpa(np.array([10.0, 5.0, 8.0, 12.0])) * 1e3
    _, g, he, active = model.energy(x, p_tri, 2)
    hess = model._assemble(he, active).toarray()
    dofs = model._free_dof_global
    h = 1e-7
    for i in rng.choice(len(dofs), 12, replace=False):
        xp, xm = x.copy(), x.copy()
        xp.ravel()[dofs[i]] += h
        xm.ravel()[dofs[i]] -= h
        (ep, gp), (em, gm) = model.energy(xp, p_tri, 1), model.energy(xm, p_tri, 1)
        assert (ep - em) / (2 * h) == pytest.approx(g[i], rel=1e-5, abs=1e-6)
        np.testing.assert_allclose((gp - gm) / (2 * h), hess[:, i], rtol=0, atol=1e-6 * np.abs(hess[:, i]).max())


def test_monotone_and_sublinear_per_chamber(model):
    for c in range(4):
        peaks = []
        for p in (4.0, 7.0, 10.0, 13.0):
            a = np.zeros(4)
            a[c] = p
            peaks.append(model.solve(a, warm=True).max_displacement_m)
        model.reset()
        assert np.all(np.diff(peaks) > 0), peaks
        # Equal pressure steps give shrinking displacement steps (the Ogden skin stiffens).
        assert np.all(np.diff(np.diff(peaks)) < 0), peaks


def test_peak_displacement_at_limits(model):
    for c in range(4):
        a = np.zeros(4)
        a[c] = LIMITS_KPA[c]
        peak_mm = model.solve(a, warm=False).max_displacement_m * 1e3
        assert 30.0 <= peak_mm <= 60.0, (model.mannequin.chamber_names[c], peak_mm)


def test_chambers_move_their_neighbours(model):
    jac = region_jacobian(model, np.full(4, 6.0))
    assert np.all(np.diag(jac) > 0)
    share = off_diagonal_share(jac)
    assert 0.1 < share < 0.8
    names = model.mannequin.chamber_names
    # The belly rides on the waist chambers: they lift its region.
    assert jac[names.index("belly"), names.index("lower_waist")] > 0.2 * jac[names.index("belly"), names.index("belly")]


def test_skin_never_inside_the_core(model):
    rng = np.random.default_rng(7)
    for _ in range(4):
        st = model.solve(rng.uniform(0, LIMITS_KPA), warm=True)
        assert signed_gap_to_core_m(model, st).min() > -2e-4


def test_warm_and_cold_agree(model):
    p = np.array([8.0, 3.0, 6.0, 9.0])
    model.solve(np.array([2.0, 9.0, 9.0, 1.0]), warm=False)
    warm = model.solve(p, warm=True)
    cold = model.solve(p, warm=False)
    np.testing.assert_allclose(warm.nodes_m, cold.nodes_m, atol=1e-5)


def test_failure_raises_instead_of_returning_garbage(mannequin):
    model = SkinModel(mannequin, SkinParams(newton_max_iter=1))
    with pytest.raises(SkinSolveError):
        model.solve(LIMITS_KPA, warm=False)


def test_bad_pressure_vectors_rejected(model):
    with pytest.raises(ValueError):
        model.solve(np.zeros(3))
    with pytest.raises(ValueError):
        model.solve(np.array([1.0, np.nan, 0.0, 0.0]))


def test_surface_mesh_for_ray_casting(model):
    st = model.solve(np.array([6.0, 0.0, 0.0, 0.0]))
    v, t = skin_surface_mesh(st)
    assert v.shape == (model.n_nodes, 3) and t.dtype == np.int32 and t.max() < len(v)
    assert region_displacement_m(model, st)[0] > 0.01


@pytest.mark.parametrize("body", ["dev_01", "dev_05"])
def test_reach_towards_targets_is_reported(model, body):
    st = model.solve(LIMITS_KPA, warm=False)
    reach = target_beyond_skin(model, st, BODIES_DIR / f"{body}_roi.ply")
    at_rest = target_beyond_skin(model, model.solve(np.zeros(4), warm=False), Path(BODIES_DIR / f"{body}_roi.ply"))
    assert 0.0 <= reach.share_beyond <= 1.0 and reach.n_vertices > 1000
    assert reach.share_beyond < at_rest.share_beyond
