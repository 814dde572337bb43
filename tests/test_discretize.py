"""First-order-hold discretization: the propagated ends against an adaptive integrator of an
independently written right-hand side, and the linear model against the nonlinear map."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from trajdiffuser.dynamics import Vehicle
from trajdiffuser.optimizer.discretize import DEFAULT_SUBSTEPS, discretize, propagate_intervals
from trajdiffuser.problem import euler_to_quaternion, sample_problem

from _reference import rhs_tau  # independent right-hand side (textbook matrix form)

K = 20


def smooth_reference(seed: int):
    """A random smooth (X, U, sigma) of the sampled problem `seed`: low-frequency sines on top of
    a straight descent, unit quaternions from smooth Euler angles, thrust near hover."""
    rng = np.random.default_rng(seed)
    p = sample_problem(100, seed)
    tau = np.linspace(0.0, 1.0, K)

    def wave(n, amp):
        c = rng.normal(size=(n, 3)) * amp
        ph = rng.uniform(0, 2 * np.pi, size=(n, 3))
        return sum(c[:, j:j + 1] * np.sin((j + 1) * np.pi * tau + ph[:, j:j + 1]) for j in range(3))

    X = np.zeros((14, K))
    X[0:3] = np.outer(p.r0, 1 - tau) + wave(3, 0.2)
    X[3:6] = np.outer(p.v0, 1 - tau) + wave(3, 0.2)
    ang = wave(3, 0.15)
    X[6:10] = np.array([euler_to_quaternion(*ang[:, k]) for k in range(K)]).T
    X[10:13] = wave(3, 0.3)
    X[13] = p.m_wet - (p.m_wet - p.m_dry) * 0.5 * tau
    U = np.zeros((3, K))
    U[0] = X[13] * 1.2 + wave(1, 0.3)[0]
    U[1:3] = wave(2, 0.2)
    sigma = rng.uniform(2.5, 5.0)
    return p, X, U, sigma


@pytest.fixture(scope="module", params=[0, 1, 2])
def case(request):
    p, X, U, sigma = smooth_reference(request.param)
    veh = Vehicle.from_problem(p)
    return p, veh, X, U, sigma, discretize(X, U, sigma, veh)


def test_shapes(case):
    p, veh, X, U, sigma, d = case
    n = K - 1
    assert d.A.shape == (n, 14, 14) and d.B.shape == (n, 14, 3) and d.C.shape == (n, 14, 3)
    assert d.S.shape == (n, 14) and d.z.shape == (n, 14) and d.x_end.shape == (n, 14)
    assert np.all(np.isfinite(d.A))


def test_x_end_equals_propagate_intervals(case):
    p, veh, X, U, sigma, d = case
    assert np.abs(d.x_end - propagate_intervals(X, U, sigma, veh)).max() <= 1e-12
    assert np.abs(d.defect - (d.x_end - X[:, 1:].T)).max() == 0.0


def test_affine_model_reproduces_reference(case):
    """x_end = A x_k + B u_k + C u_{k+1} + S sigma + z at the reference itself."""
    p, veh, X, U, sigma, d = case
    pred = (np.einsum("nij,jn->ni", d.A, X[:, :-1]) + np.einsum("nij,jn->ni", d.B, U[:, :-1])
            + np.einsum("nij,jn->ni", d.C, U[:, 1:]) + d.S * sigma + d.z)
    assert np.abs(pred - d.x_end).max() <= 1e-10


def test_x_end_matches_solve_ivp(case):
    p, veh, X, U, sigma, d = case
    rhs = rhs_tau(p)
    dtau = 1.0 / (K - 1)
    errs = []
    for k in range(K - 1):
        sol = solve_ivp(rhs, (0.0, dtau), X[:, k], method="DOP853", rtol=1e-10, atol=1e-12,
                        args=(U[:, k], U[:, k + 1], dtau, sigma))
        assert sol.success
        errs.append(np.abs(sol.y[:, -1] - d.x_end[k]).max())
    assert max(errs) <= 1e-6, f"max RK4({DEFAULT_SUBSTEPS}) interval error {max(errs):.2e}"


def test_linear_model_is_first_order_accurate(case):
    """The error of the linear prediction of a perturbed (X, U, sigma) is second order: it drops
    ~4x when the perturbation is halved, and is far below the first-order change."""
    p, veh, X, U, sigma, d = case
    rng = np.random.default_rng(99)
    dX = rng.normal(size=X.shape)
    dX[13] = np.abs(dX[13])  # keep the mass positive
    dU = rng.normal(size=U.shape)
    ds = 1.0

    def err(eps):
        x_new = propagate_intervals(X + eps * dX, U + eps * dU, sigma + eps * ds, veh)
        lin = (d.x_end + eps * (np.einsum("nij,jn->ni", d.A, dX[:, :-1]) + np.einsum("nij,jn->ni", d.B, dU[:, :-1])
                                + np.einsum("nij,jn->ni", d.C, dU[:, 1:]) + d.S * ds))
        return np.abs(x_new - lin).max(), np.abs(x_new - d.x_end).max()

    e1, change1 = err(1e-3)
    e2, _ = err(5e-4)
    e3, _ = err(2.5e-4)
    assert e1 < 1e-2 * change1, (e1, change1)
    assert 3.5 < e1 / e2 < 4.5, (e1, e2)
    assert 3.5 < e2 / e3 < 4.5, (e2, e3)


def _fd(veh, X, U, sigma, dX=0.0, dU=0.0, ds=0.0, h=1e-6):
    fp = propagate_intervals(X + h * dX, U + h * dU, sigma + h * ds, veh)
    fm = propagate_intervals(X - h * dX, U - h * dU, sigma - h * ds, veh)
    return (fp - fm) / (2 * h)


def test_state_and_time_sensitivities_against_finite_differences(case):
    p, veh, X, U, sigma, d = case
    A_fd = np.empty_like(d.A)
    for j in range(14):
        dX = np.zeros_like(X)
        dX[j] = 1.0
        A_fd[:, :, j] = _fd(veh, X, U, sigma, dX=dX)
    S_fd = _fd(veh, X, U, sigma, ds=1.0)
    assert np.abs(A_fd - d.A).max() <= 1e-6 * (1 + np.abs(d.A).max())
    assert np.abs(S_fd - d.S).max() <= 1e-6 * (1 + np.abs(d.S).max())


def test_control_sensitivities_against_finite_differences(case):
    """B (u_k) and C (u_{k+1}) separately, so that swapping them cannot cancel: shifting the
    controls of even nodes moves only u_k of even intervals and only u_{k+1} of odd ones."""
    p, veh, X, U, sigma, d = case
    B_fd, C_fd = np.empty_like(d.B), np.empty_like(d.C)
    k = np.arange(K - 1)
    for parity in (0, 1):
        for j in range(3):
            dU = np.zeros_like(U)
            dU[j, parity::2] = 1.0
            col = _fd(veh, X, U, sigma, dU=dU)
            B_fd[k % 2 == parity, :, j] = col[k % 2 == parity]
            C_fd[k % 2 != parity, :, j] = col[k % 2 != parity]
    assert np.abs(B_fd - d.B).max() <= 1e-6 * (1 + np.abs(d.B).max())
    assert np.abs(C_fd - d.C).max() <= 1e-6 * (1 + np.abs(d.C).max())
    assert np.abs(d.B - d.C).max() > 1e-3  # the test can tell them apart
