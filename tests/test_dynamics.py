"""Equations of motion: analytic Jacobians against finite differences, quaternion conventions
(checked against rotations written out by hand), and invariants of the kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from trajdiffuser.dynamics import Vehicle, dcm_inertial_from_body, f, jacobians, omega_matrix, quat_mul, skew
from trajdiffuser.layout import M, N_STATE, OMEGA, Q
from trajdiffuser.problem import sample_problem

E1, E2, E3 = np.eye(3)


def rot(axis: np.ndarray, angle: float) -> np.ndarray:
    """Active right-handed rotation by `angle` about unit `axis` (Rodrigues)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def axis_quat(axis, angle) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * a])


@pytest.fixture(scope="module")
def veh() -> Vehicle:
    # a non-diagonal inertia and an off-axis thrust point, so that every Jacobian block is exercised
    p = sample_problem(0, 0).replace(J_B=((0.012, 0.001, -0.0005), (0.001, 0.01, 0.0002), (-0.0005, 0.0002, 0.011)),
                                     r_T_B=(-0.01, 0.002, -0.001), alpha_m=0.02, g=(-1.0, 0.05, -0.02))
    return Vehicle.from_problem(p)


def random_states(rng, n: int, unit_q: bool) -> tuple[np.ndarray, np.ndarray]:
    x = rng.normal(size=(n, N_STATE))
    q = rng.normal(size=(n, 4))
    if unit_q:
        q /= np.linalg.norm(q, axis=1, keepdims=True)
    else:
        q *= rng.uniform(0.7, 1.3, size=(n, 1)) / np.linalg.norm(q, axis=1, keepdims=True)
    x[:, Q] = q
    x[:, M] = rng.uniform(0.5, 5.0, size=(n, 1))
    u = rng.normal(scale=3.0, size=(n, 3))
    return x, u


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("unit_q", [True, False])
def test_jacobians_match_central_differences(veh, seed, unit_q):
    rng = np.random.default_rng(seed)
    x, u = random_states(rng, 6, unit_q)
    fx, A, B = jacobians(x, u, veh)
    assert np.allclose(fx, f(x, u, veh), rtol=0, atol=1e-14)
    h = 1e-6
    A_fd = np.empty_like(A)
    for j in range(N_STATE):
        dx = np.zeros_like(x)
        dx[:, j] = h
        A_fd[:, :, j] = (f(x + dx, u, veh) - f(x - dx, u, veh)) / (2 * h)
    B_fd = np.empty_like(B)
    for j in range(3):
        du = np.zeros_like(u)
        du[:, j] = h
        B_fd[:, :, j] = (f(x, u + du, veh) - f(x, u - du, veh)) / (2 * h)
    scale = 1.0 + np.abs(A).max()
    assert np.abs(A - A_fd).max() <= 1e-7 * scale, np.abs(A - A_fd).max()
    assert np.abs(B - B_fd).max() <= 1e-7 * (1.0 + np.abs(B).max()), np.abs(B - B_fd).max()


def test_f_matches_hand_written_equations(veh):
    rng = np.random.default_rng(5)
    x, u = random_states(rng, 4, unit_q=True)
    dx = f(x, u, veh)
    for n in range(4):
        q, w, m = x[n, Q], x[n, OMEGA], x[n, 13]
        C = rot_from_quat(q)
        assert dx[n, 0:3] == pytest.approx(x[n, 3:6], abs=1e-14)
        assert dx[n, 3:6] == pytest.approx(C @ u[n] / m + veh.g, abs=1e-12)
        # dq/dt = 1/2 q (x) (0, w), written out
        qw = np.array([-q[1:] @ w, *(q[0] * w + np.cross(q[1:], w))])
        assert dx[n, 6:10] == pytest.approx(0.5 * qw, abs=1e-12)
        domega = np.linalg.solve(veh.J, np.cross(veh.r_T, u[n]) - np.cross(w, veh.J @ w))
        assert dx[n, 10:13] == pytest.approx(domega, rel=1e-10, abs=1e-10)
        assert dx[n, 13] == pytest.approx(-veh.alpha_m * np.linalg.norm(u[n]), rel=1e-14)


def rot_from_quat(q: np.ndarray) -> np.ndarray:
    """Textbook rotation matrix of a unit quaternion (scalar first), via Rodrigues."""
    angle = 2 * math.atan2(np.linalg.norm(q[1:]), q[0])
    if np.linalg.norm(q[1:]) == 0:
        return np.eye(3)
    return rot(q[1:], angle)


# ---------------------------------------------------------------------------------------
# quaternion conventions
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("a", [0.3, -0.7, math.pi / 2, 2.5])
def test_dcm_rotation_about_e2(a):
    """q = (cos a/2, 0, sin a/2, 0): C_{I<-B} is the right-handed rotation by a about e2, so the
    body thrust axis e1 points along (cos a, 0, -sin a) in the (up, 2, 3) inertial frame."""
    C = dcm_inertial_from_body(axis_quat(E2, a))
    assert C @ E1 == pytest.approx([math.cos(a), 0.0, -math.sin(a)], abs=1e-14)
    assert C @ E2 == pytest.approx(E2, abs=1e-14)
    assert C == pytest.approx(rot(E2, a), abs=1e-14)
    assert C.T @ (C @ E1) == pytest.approx(E1, abs=1e-14)  # C^T = C_{B<-I} maps it back


@pytest.mark.parametrize("seed", range(4))
def test_dcm_orthonormal_and_matches_rodrigues(seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(10, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    C = dcm_inertial_from_body(q)
    for n in range(10):
        assert C[n] @ C[n].T == pytest.approx(np.eye(3), abs=1e-13)
        assert np.linalg.det(C[n]) == pytest.approx(1.0, abs=1e-13)
        assert C[n] == pytest.approx(rot_from_quat(q[n]), abs=1e-12)
        assert dcm_inertial_from_body(-q[n]) == pytest.approx(C[n], abs=1e-15)  # double cover
    # homogeneous form: a scaled quaternion scales the matrix by |q|^2
    assert dcm_inertial_from_body(1.2 * q) == pytest.approx(1.44 * C, abs=1e-12)


def test_quat_mul_properties():
    rng = np.random.default_rng(3)
    p, q, r = rng.normal(size=(3, 4))
    ident = np.array([1.0, 0, 0, 0])
    assert quat_mul(ident, q) == pytest.approx(q)
    assert quat_mul(q, ident) == pytest.approx(q)
    assert quat_mul(quat_mul(p, q), r) == pytest.approx(quat_mul(p, quat_mul(q, r)))
    assert np.linalg.norm(quat_mul(p, q)) == pytest.approx(np.linalg.norm(p) * np.linalg.norm(q))
    # i j = k (Hamilton)
    assert quat_mul(np.array([0, 1.0, 0, 0]), np.array([0, 0, 1.0, 0])) == pytest.approx([0, 0, 0, 1.0])
    # the DCM is a homomorphism: C(p q) = C(p) C(q)
    pu, qu = p / np.linalg.norm(p), q / np.linalg.norm(q)
    assert dcm_inertial_from_body(quat_mul(pu, qu)) == pytest.approx(
        dcm_inertial_from_body(pu) @ dcm_inertial_from_body(qu), abs=1e-13)
    batch = quat_mul(rng.normal(size=(5, 4)), rng.normal(size=(5, 4)))
    assert batch.shape == (5, 4)


def test_skew_and_omega_matrix():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(2, 3))
    assert skew(a) @ b == pytest.approx(np.cross(a, b))
    q = rng.normal(size=4)
    # Omega(w) q = q (x) (0, w)
    assert omega_matrix(a) @ q == pytest.approx(quat_mul(q, np.concatenate([[0.0], a])))


# ---------------------------------------------------------------------------------------
# kinematics
# ---------------------------------------------------------------------------------------

def _integrate(x0, u, veh, t_end):
    rhs = lambda t, x: f(x[None, :], u[None, :], veh)[0]  # noqa: E731
    return solve_ivp(rhs, (0.0, t_end), x0, method="DOP853", rtol=1e-11, atol=1e-12, dense_output=True)


@pytest.mark.parametrize("seed", [0, 1])
def test_integrated_quaternion_keeps_unit_norm(veh, seed):
    rng = np.random.default_rng(seed)
    x, u = random_states(rng, 1, unit_q=True)
    x[0, OMEGA] = rng.normal(scale=2.0, size=3)  # tumbling
    sol = _integrate(x[0], 0.3 * u[0], veh, 5.0)
    assert sol.success
    norms = np.linalg.norm(sol.y[6:10], axis=0)
    assert np.abs(norms - 1.0).max() < 1e-8


def test_constant_body_rate_rotates_about_body_axis():
    """Torque-free, isotropic inertia: omega stays constant and the attitude after t is
    C(q0) R(omega_hat, |omega| t) -- omega is a body-frame rate."""
    p = sample_problem(0, 1)  # default J_B = 0.01 I
    veh = Vehicle.from_problem(p)
    w = np.array([0.3, -0.8, 0.5])
    q0 = axis_quat([1.0, 2.0, -0.5], 0.9)
    x0 = np.concatenate([np.zeros(6), q0, w, [2.0]])
    t = 1.7
    sol = _integrate(x0, np.zeros(3), veh, t)
    qt = sol.y[6:10, -1]
    assert sol.y[10:13, -1] == pytest.approx(w, abs=1e-12)
    expected = dcm_inertial_from_body(q0) @ rot(w, np.linalg.norm(w) * t)
    assert dcm_inertial_from_body(qt) == pytest.approx(expected, abs=1e-9)


def test_thrust_along_body_axis_accelerates_along_it():
    p = sample_problem(0, 1)
    veh = Vehicle.from_problem(p)
    a = 0.4
    x = np.concatenate([np.zeros(6), axis_quat(E2, a), np.zeros(3), [2.0]])[None, :]
    u = np.array([[3.0, 0.0, 0.0]])
    dx = f(x, u, veh)[0]
    assert dx[3:6] == pytest.approx(1.5 * np.array([math.cos(a), 0.0, -math.sin(a)]) + np.array(p.g), abs=1e-14)
    assert dx[10:13] == pytest.approx(np.zeros(3), abs=1e-14)  # r_T along e1: no torque from axial thrust
    assert dx[13] == pytest.approx(-p.alpha_m * 3.0)
