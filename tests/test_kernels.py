"""The compiled kernels of the discretization: one node against the vectorized numpy
dynamics, the sparsity the sensitivity product is written for, and the whole discretization
against the former numpy implementation (tests/_reference.py)."""

from __future__ import annotations

import numpy as np
import pytest

from trajdiffuser.dynamics import Vehicle, f, jacobians
from trajdiffuser.layout import M, N_CONTROL, N_STATE, Q
from trajdiffuser.optimizer import kernels
from trajdiffuser.optimizer.discretize import discretize, propagate_intervals
from trajdiffuser.problem import sample_problem

from _reference import discretize_numpy, propagate_numpy
from test_discretize import smooth_reference

# a non-diagonal (symmetric positive-definite) inertia and an off-axis thrust point, so that
# every block of the Jacobians, and J^-1 in full, is exercised
J_FULL = ((0.012, 0.001, -0.0005), (0.001, 0.01, 0.0002), (-0.0005, 0.0002, 0.011))


def vehicles() -> dict[str, Vehicle]:
    p = sample_problem(0, 0)
    full = p.replace(J_B=J_FULL, r_T_B=(-0.01, 0.002, -0.001), alpha_m=0.02, g=(-1.0, 0.05, -0.02))
    return {"sample": Vehicle.from_problem(p), "full_J": Vehicle.from_problem(full)}


VEHICLES = vehicles()


def args(veh: Vehicle) -> tuple:
    return veh.g, float(veh.alpha_m), veh.r_T, veh.J, veh.J_inv


def random_states(seed: int, n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Random nodes; quaternions of norm 0.7 .. 1.3 (SCvx iterates are not exactly unit)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, N_STATE))
    q = rng.normal(size=(n, 4))
    x[:, Q] = q * rng.uniform(0.7, 1.3, size=(n, 1)) / np.linalg.norm(q, axis=1, keepdims=True)
    x[:, M] = rng.uniform(0.5, 5.0, size=(n, 1))
    u = rng.normal(scale=3.0, size=(n, N_CONTROL))
    return x, u


def close(a, b, rel=1e-12) -> bool:
    return np.abs(a - b).max() <= rel * max(1.0, np.abs(b).max())


@pytest.mark.parametrize("name", VEHICLES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_f_node_matches_dynamics(name, seed):
    veh = VEHICLES[name]
    x, u = random_states(seed)
    ref = f(x, u, veh)
    out = np.empty(N_STATE)
    for i in range(len(x)):
        kernels.f_node(x[i], u[i], *args(veh), out)
        assert close(out, ref[i], 1e-14), i


@pytest.mark.parametrize("name", VEHICLES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jacobians_node_match_dynamics(name, seed):
    """Also reusing A and B from node to node, as the integrator does."""
    veh = VEHICLES[name]
    x, u = random_states(seed)
    fx_ref, A_ref, B_ref = jacobians(x, u, veh)
    fx, A, B = np.empty(N_STATE), np.zeros((N_STATE, N_STATE)), np.zeros((N_STATE, N_CONTROL))
    for i in range(len(x)):
        kernels.jacobians_node(x[i], u[i], *args(veh), fx, A, B)
        assert close(fx, fx_ref[i], 1e-14) and close(A, A_ref[i], 1e-14) and close(B, B_ref[i], 1e-14), i


def test_jacobians_node_floors_the_thrust_norm():
    veh = VEHICLES["full_J"]
    x, _ = random_states(3, 1)
    u = np.zeros((1, N_CONTROL))
    fx_ref, A_ref, B_ref = jacobians(x, u, veh)
    fx, A, B = np.empty(N_STATE), np.zeros((N_STATE, N_STATE)), np.zeros((N_STATE, N_CONTROL))
    kernels.jacobians_node(x[0], u[0], *args(veh), fx, A, B)
    assert np.all(np.isfinite(B)) and close(fx, fx_ref[0]) and close(A, A_ref[0]) and close(B, B_ref[0])


def test_a_blocks_cover_the_nonzeros_of_A():
    """_sigma_a_times_m only visits A_BLOCKS and the r' = v identity: df/dx must be zero elsewhere
    (in particular in the r columns, which the sensitivities skip)."""
    mask = np.zeros((N_STATE, N_STATE), dtype=bool)
    mask[0:3, 3:6] = np.eye(3, dtype=bool)
    for r0, r1, c0, c1 in kernels.A_BLOCKS:
        mask[r0:r1, c0:c1] = True
    assert mask.sum() == 55 and not mask[:, :kernels.FIRST_COL].any()
    for veh in VEHICLES.values():
        x, u = random_states(4, 20)
        _, A, _ = jacobians(x, u, veh)
        assert np.all(A[:, ~mask] == 0.0)
        assert np.all(A[:, 0:3, 3:6] == np.eye(3))


def sensitivity_cases():
    """(vehicle, X, U, sigma): the smooth references of test_discretize and a rougher random one."""
    for seed in (0, 1, 2):
        p, X, U, sigma = smooth_reference(seed)
        yield f"smooth{seed}", Vehicle.from_problem(p), X, U, sigma
    rng = np.random.default_rng(5)
    x, u = random_states(6, 12)
    yield "random_full_J", VEHICLES["full_J"], x.T.copy(), u.T.copy(), rng.uniform(1.0, 6.0)


CASES = {name: rest for name, *rest in sensitivity_cases()}


@pytest.mark.parametrize("name", CASES)
@pytest.mark.parametrize("substeps", [1, 3, 6])
def test_discretize_matches_numpy_reference(name, substeps):
    veh, X, U, sigma = CASES[name]
    d = discretize(X, U, sigma, veh, substeps)
    ref = discretize_numpy(X, U, sigma, veh, substeps)
    for field in ("A", "B", "C", "S", "x_end"):
        assert close(getattr(d, field), ref[field]), field
    # z = x_end - A x - ... cancels: compare at the scale of its terms
    scale = max(np.abs(ref["x_end"]).max(), np.abs(np.einsum("nij,jn->ni", ref["A"], X[:, :-1])).max())
    assert np.abs(d.z - ref["z"]).max() <= 1e-12 * scale
    assert np.array_equal(d.defect, d.x_end - X[:, 1:].T)


@pytest.mark.parametrize("name", CASES)
def test_propagate_intervals_matches_numpy_reference(name):
    veh, X, U, sigma = CASES[name]
    assert close(propagate_intervals(X, U, sigma, veh), propagate_numpy(X, U, sigma, veh))


def test_any_input_layout_gives_the_same_result_and_one_specialization():
    """Non-contiguous, Fortran-ordered or integer inputs are converted, not compiled anew."""
    veh, X, U, sigma = CASES["smooth0"]
    d = discretize(X, U, sigma, veh)
    wide = np.zeros((X.shape[0], 2 * X.shape[1]))
    wide[:, ::2] = X
    for X_in, U_in in ((np.asfortranarray(X), np.asfortranarray(U)), (wide[:, ::2], U.tolist())):
        assert np.array_equal(discretize(X_in, U_in, sigma, veh).A, d.A)
    discretize(X.round(), U.round().astype(int), int(round(sigma)), veh, np.int32(2))
    from trajdiffuser.optimizer import discretize as discretize_module

    if discretize_module.kernels is kernels:  # the JIT (no ahead-of-time build): one specialization
        assert len(kernels.foh_discretize.signatures) == 1
    else:  # the ahead-of-time build takes exactly the one layout: the conversions above reached it
        assert discretize_module.kernels.__name__.endswith("_kernels_aot")


@pytest.mark.slow
def test_ahead_of_time_kernels_equal_the_jit_ones(tmp_path):
    """The ahead-of-time build (make install) computes exactly what the JIT kernels do, and
    a build of another kernels.py is not loaded."""
    from trajdiffuser.optimizer import aot

    pytest.importorskip("numba.pycc")
    out = aot.build(tmp_path)
    import importlib.util

    so = next(out.glob(f"{aot.MODULE}*.so"))
    spec = importlib.util.spec_from_file_location(aot.MODULE, so)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    rng = np.random.default_rng(5)
    from trajdiffuser.demo import DEFAULT_PROBLEM
    from trajdiffuser.dynamics import Vehicle
    from trajdiffuser.optimizer.discretize import _vehicle_args
    from trajdiffuser.optimizer.scvx import cold_start

    guess = cold_start(DEFAULT_PROBLEM)
    X = np.ascontiguousarray(guess.x + 0.01 * rng.standard_normal(guess.x.shape))
    U = np.ascontiguousarray(guess.u)
    args = (X, U, float(guess.t_f), 4, *_vehicle_args(Vehicle.from_problem(DEFAULT_PROBLEM)))
    for got, want in zip(module.foh_discretize(*args), kernels.foh_discretize(*args)):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(module.foh_propagate(*args), kernels.foh_propagate(*args))
    assert (tmp_path / aot.STAMP.name).read_text().strip() == aot.source_hash()


def test_a_stale_ahead_of_time_build_is_not_used(monkeypatch, tmp_path):
    from trajdiffuser.optimizer import aot

    stamp = tmp_path / "stamp"
    stamp.write_text("0" * 64)
    monkeypatch.setattr(aot, "STAMP", stamp)
    assert aot.load_kernels() is kernels
