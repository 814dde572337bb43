"""Compiled (numba) kernels of the first-order-hold discretization.

The numpy functions of trajdiffuser.dynamics are vectorized over nodes, but a discretization
batches only K-1 intervals, so with them it spent its time in the overhead of thousands of
tiny numpy calls. Here the same arithmetic runs as plain loops, one interval at a time:

  * `f_node`, `jacobians_node`: dx/dt, df/dx (14 x 14) and df/du (14 x 3) of one node, with
    the conventions of trajdiffuser.dynamics (checked against it in tests/test_kernels.py);
  * `foh_discretize`, `foh_propagate`: RK4 over every interval, of the state and of the
    sensitivities M = [Phi, P_B, P_C, P_S] (14 x 21), as described in discretize.py.

Vehicle constants are passed as plain arguments (g, alpha_m, r_T, J, J_inv) so that the
kernels see no Python objects. Arrays must be C-contiguous float64; discretize.py ensures it,
which also keeps numba to one compiled (and cached) specialization per kernel.

error_model="numpy": division by zero gives inf/nan like the numpy code, not an exception.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from ..dynamics import _EPS_THRUST  # the same floor on |T| as dynamics.jacobians
from ..layout import N_CONTROL, N_STATE

from .columns import COL_B, COL_C, COL_S, N_SENS  # noqa: F401  (the layout of M, numba-free)

# Structural nonzeros of A = df/dx besides the r' = v identity A[0:3, 3:6] (row and column
# ranges, end exclusive): v' on q and m, q' on q and omega, omega' on omega; m' has none.
# 55 of the 196 entries (the zero diagonal of the Omega block included). _sigma_a_times_m is
# written out for this pattern; tests/test_kernels.py checks it against dynamics.jacobians.
A_BLOCKS = ((3, 6, 6, 10), (3, 6, 13, 14), (6, 10, 6, 13), (10, 13, 10, 13))

# f does not depend on r (A has no nonzero in columns 0..2), so Phi[:, 0:3] stays the identity
# exactly: the sensitivity loops start at this column.
FIRST_COL = 3

_jit = numba.njit(cache=True, error_model="numpy")


# ---------------------------------------------------------------------------------------
# one node
# ---------------------------------------------------------------------------------------

@_jit
def _dcm(x, C):
    """C_{I<-B}(q) into C (3 x 3), the homogeneous form of dynamics.dcm_inertial_from_body."""
    q0, q1, q2, q3 = x[6], x[7], x[8], x[9]
    C[0, 0] = q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3
    C[0, 1] = 2 * (q1 * q2 - q0 * q3)
    C[0, 2] = 2 * (q1 * q3 + q0 * q2)
    C[1, 0] = 2 * (q1 * q2 + q0 * q3)
    C[1, 1] = q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3
    C[1, 2] = 2 * (q2 * q3 - q0 * q1)
    C[2, 0] = 2 * (q1 * q3 - q0 * q2)
    C[2, 1] = 2 * (q2 * q3 + q0 * q1)
    C[2, 2] = q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3


@_jit
def _rates(x, u, g, r_T, J, J_inv, C, out):
    """out[0:13] = r', v', q', omega' given C = C_{I<-B}(q); the mass rate is left to the caller
    (f and the Jacobians floor |T| differently)."""
    for i in range(3):
        out[i] = x[3 + i]
        out[3 + i] = (C[i, 0] * u[0] + C[i, 1] * u[1] + C[i, 2] * u[2]) / x[13] + g[i]
    # q' = 1/2 Omega(omega) q
    q0, q1, q2, q3 = x[6], x[7], x[8], x[9]
    w1, w2, w3 = x[10], x[11], x[12]
    out[6] = 0.5 * (-w1 * q1 - w2 * q2 - w3 * q3)
    out[7] = 0.5 * (w1 * q0 + w3 * q2 - w2 * q3)
    out[8] = 0.5 * (w2 * q0 - w3 * q1 + w1 * q3)
    out[9] = 0.5 * (w3 * q0 + w2 * q1 - w1 * q2)
    # omega' = J^-1 (r_T x T - omega x J omega)
    Jw0 = J[0, 0] * w1 + J[0, 1] * w2 + J[0, 2] * w3
    Jw1 = J[1, 0] * w1 + J[1, 1] * w2 + J[1, 2] * w3
    Jw2 = J[2, 0] * w1 + J[2, 1] * w2 + J[2, 2] * w3
    t0 = (r_T[1] * u[2] - r_T[2] * u[1]) - (w2 * Jw2 - w3 * Jw1)
    t1 = (r_T[2] * u[0] - r_T[0] * u[2]) - (w3 * Jw0 - w1 * Jw2)
    t2 = (r_T[0] * u[1] - r_T[1] * u[0]) - (w1 * Jw1 - w2 * Jw0)
    for i in range(3):
        out[10 + i] = J_inv[i, 0] * t0 + J_inv[i, 1] * t1 + J_inv[i, 2] * t2


@_jit
def _norm3(u):
    return math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])


@_jit
def f_node(x, u, g, alpha_m, r_T, J, J_inv, out):
    """dx/dt (14,) of one node into out: one row of dynamics.f."""
    C = np.empty((3, 3))
    _dcm(x, C)
    _rates(x, u, g, r_T, J, J_inv, C, out)
    out[13] = -alpha_m * _norm3(u)


@_jit
def jacobians_node(x, u, g, alpha_m, r_T, J, J_inv, fx, A, B):
    """f (14,), A = df/dx (14 x 14) and B = df/du (14 x 3) of one node into fx, A, B: one node
    of dynamics.jacobians (including its floor on |T|).

    Only the structural nonzeros (A_BLOCKS, the r' identity, rows 3:6, 10:13, 13 of B) are
    written: A and B must come in zeroed, and can be reused since the pattern never changes.
    """
    C = B[3:6]  # C_{I<-B} is built where B keeps C / m (no allocation), scaled at the end
    _dcm(x, C)
    _rates(x, u, g, r_T, J, J_inv, C, fx)
    T_norm = max(_norm3(u), _EPS_THRUST)
    fx[13] = -alpha_m * T_norm
    inv_m = 1.0 / x[13]
    for i in range(3):
        A[i, 3 + i] = 1.0
    _velocity_rows(x, u, C, inv_m, A)
    _attitude_rows(x, A)
    _rate_rows(x, J, J_inv, A)
    for i in range(3):
        for j in range(3):
            C[i, j] *= inv_m
            # J^-1 [r_T]x, constant, but cheap enough to rewrite
            B[10 + i, j] = _skew_times(J_inv, r_T, i, j)
        B[13, i] = -alpha_m * u[i] / T_norm


@_jit
def _skew(a, i, j):
    """([a]x)_ij, with [a]x b = a x b."""
    if i == j:
        return 0.0
    k = 3 - i - j  # the third index
    # +a_k for (i, j) = (2, 1), (0, 2), (1, 0), i.e. j = i - 1 mod 3; -a_k otherwise
    return a[k] if j == (i + 2) % 3 else -a[k]


@_jit
def _skew_times(M, a, i, j):
    """(M [a]x)_ij for a 3 x 3 M."""
    return M[i, 0] * _skew(a, 0, j) + M[i, 1] * _skew(a, 1, j) + M[i, 2] * _skew(a, 2, j)


@_jit
def _velocity_rows(x, u, C, inv_m, A):
    """A[3:6, 6:10] = d(C(q) T)/dq / m and A[3:6, 13] = -C T / m^2, from
    C(q) T = (q0^2 - |qv|^2) T + 2 (qv.T) qv + 2 q0 qv x T."""
    q0 = x[6]
    qv = x[7:10]
    qT = qv[0] * u[0] + qv[1] * u[1] + qv[2] * u[2]
    m = x[13]
    for i in range(3):
        a, b = (i + 1) % 3, (i + 2) % 3
        A[3 + i, 6] = 2.0 * (q0 * u[i] + (qv[a] * u[b] - qv[b] * u[a])) * inv_m
        for j in range(3):
            d = qT if i == j else 0.0
            A[3 + i, 7 + j] = 2.0 * (d + qv[i] * u[j] - u[i] * qv[j] - q0 * _skew(u, i, j)) * inv_m
        CT = C[i, 0] * u[0] + C[i, 1] * u[1] + C[i, 2] * u[2]
        A[3 + i, 13] = -CT / (m * m)


@_jit
def _attitude_rows(x, A):
    """A[6:10, 6:10] = Omega(omega) / 2 and A[6:10, 10:13] = d(q')/d(omega)."""
    q0, w1, w2, w3 = x[6], x[10], x[11], x[12]
    qv = x[7:10]
    A[6, 7], A[6, 8], A[6, 9] = -0.5 * w1, -0.5 * w2, -0.5 * w3
    A[7, 6], A[7, 8], A[7, 9] = 0.5 * w1, 0.5 * w3, -0.5 * w2
    A[8, 6], A[8, 7], A[8, 9] = 0.5 * w2, -0.5 * w3, 0.5 * w1
    A[9, 6], A[9, 7], A[9, 8] = 0.5 * w3, 0.5 * w2, -0.5 * w1
    for j in range(3):
        A[6, 10 + j] = -0.5 * qv[j]
        for i in range(3):
            d = q0 if i == j else 0.0
            A[7 + i, 10 + j] = 0.5 * (d + _skew(qv, i, j))


@_jit
def _rate_rows(x, J, J_inv, A):
    """A[10:13, 10:13] = J^-1 D with D = [J omega]x - [omega]x J, one column of D at a time."""
    w = x[10:13]
    Jw0 = J[0, 0] * w[0] + J[0, 1] * w[1] + J[0, 2] * w[2]
    Jw1 = J[1, 0] * w[0] + J[1, 1] * w[1] + J[1, 2] * w[2]
    Jw2 = J[2, 0] * w[0] + J[2, 1] * w[1] + J[2, 2] * w[2]
    for j in range(3):
        # column j of [J omega]x is (J omega) x e_j, of [omega]x J it is omega x J[:, j]
        e0, e1, e2 = (1.0 if j == 0 else 0.0), (1.0 if j == 1 else 0.0), (1.0 if j == 2 else 0.0)
        d0 = (Jw1 * e2 - Jw2 * e1) - (w[1] * J[2, j] - w[2] * J[1, j])
        d1 = (Jw2 * e0 - Jw0 * e2) - (w[2] * J[0, j] - w[0] * J[2, j])
        d2 = (Jw0 * e1 - Jw1 * e0) - (w[0] * J[1, j] - w[1] * J[0, j])
        for i in range(3):
            A[10 + i, 10 + j] = J_inv[i, 0] * d0 + J_inv[i, 1] * d1 + J_inv[i, 2] * d2


# ---------------------------------------------------------------------------------------
# sensitivities: dM/dtau = sigma (A M + B [lam_minus, lam_plus] in P_B, P_C) + f in P_S
# ---------------------------------------------------------------------------------------

@_jit
def _sigma_a_times_m(A, M, sigma, out):
    """out = sigma A @ M over the columns FIRST_COL.., visiting only the nonzeros of A (A_BLOCKS).

    One loop per block row, with that row's entries of A in scalars: every output is then a
    short sum kept in registers, and the contiguous column loop vectorizes (6x faster than
    accumulating out[i, c] += a M[j, c], which has to go through memory as out may alias M).
    """
    for i in range(3):  # r' = v
        for c in range(FIRST_COL, N_SENS):
            out[i, c] = sigma * M[3 + i, c]
    for i in range(3, 6):  # v' <- q, m
        a6, a7, a8, a9, a13 = A[i, 6], A[i, 7], A[i, 8], A[i, 9], A[i, 13]
        for c in range(FIRST_COL, N_SENS):
            out[i, c] = sigma * (a6 * M[6, c] + a7 * M[7, c] + a8 * M[8, c] + a9 * M[9, c] + a13 * M[13, c])
    for i in range(6, 10):  # q' <- q, omega
        a6, a7, a8, a9, a10, a11, a12 = A[i, 6], A[i, 7], A[i, 8], A[i, 9], A[i, 10], A[i, 11], A[i, 12]
        for c in range(FIRST_COL, N_SENS):
            out[i, c] = sigma * (a6 * M[6, c] + a7 * M[7, c] + a8 * M[8, c] + a9 * M[9, c]
                                 + a10 * M[10, c] + a11 * M[11, c] + a12 * M[12, c])
    for i in range(10, 13):  # omega' <- omega
        a10, a11, a12 = A[i, 10], A[i, 11], A[i, 12]
        for c in range(FIRST_COL, N_SENS):
            out[i, c] = sigma * (a10 * M[10, c] + a11 * M[11, c] + a12 * M[12, c])
    for c in range(FIRST_COL, N_SENS):  # m' has no state dependence
        out[13, c] = 0.0


@_jit
def _sens_rhs(x, M, u, lam_minus, lam_plus, sigma, g, alpha_m, r_T, J, J_inv, fx, A, B, dx, dM):
    """dx = sigma f(x, u) and dM = dM/dtau at one RK4 stage."""
    jacobians_node(x, u, g, alpha_m, r_T, J, J_inv, fx, A, B)
    _sigma_a_times_m(A, M, sigma, dM)
    s_minus, s_plus = sigma * lam_minus, sigma * lam_plus
    for i in range(N_STATE):
        dx[i] = sigma * fx[i]
        for j in range(N_CONTROL):
            dM[i, COL_B + j] += s_minus * B[i, j]
            dM[i, COL_C + j] += s_plus * B[i, j]
        dM[i, COL_S] += fx[i]


# RK4 tableau: stage time offsets (in steps h), weights in the sum k1 + 2 k2 + 2 k3 + k4,
# and the increment (in h) from x to the next stage's input
_RK4_C = (0.0, 0.5, 0.5, 1.0)
_RK4_W = (1.0, 2.0, 2.0, 1.0)
_RK4_NEXT = (0.5, 0.5, 1.0, 0.0)  # (none after the last stage)


@_jit
def _foh_control(u0, u1, lam_plus, u):
    """u = lam_minus u0 + lam_plus u1."""
    for j in range(N_CONTROL):
        u[j] = (1.0 - lam_plus) * u0[j] + lam_plus * u1[j]


@_jit
def _axpy(x, M, a, kx, kM, out_x, out_M):
    """(out_x, out_M) = (x, M) + a (kx, kM) over the state and the sensitivity columns
    FIRST_COL.. (out may alias the inputs)."""
    for i in range(N_STATE):
        out_x[i] = x[i] + a * kx[i]
        for c in range(FIRST_COL, N_SENS):
            out_M[i, c] = M[i, c] + a * kM[i, c]


@_jit
def _sens_interval(x, M, u0, u1, sigma, dtau, substeps, g, alpha_m, r_T, J, J_inv):
    """RK4 of x (14,) and M (14 x 21, entering as [I, 0, 0, 0]) over one interval, in place."""
    h = dtau / substeps
    fx, dx, xt, acc_x = np.empty(N_STATE), np.empty(N_STATE), np.empty(N_STATE), np.empty(N_STATE)
    A, B = np.zeros((N_STATE, N_STATE)), np.zeros((N_STATE, N_CONTROL))
    dM, Mt, acc_M = M.copy(), M.copy(), M.copy()  # columns < FIRST_COL are never touched
    u = np.empty(N_CONTROL)
    s = 0.0
    for _ in range(substeps):
        acc_x[:] = 0.0
        acc_M[:, FIRST_COL:] = 0.0
        xt[:] = x
        Mt[:, FIRST_COL:] = M[:, FIRST_COL:]
        for st in range(4):
            lam_plus = (s + _RK4_C[st] * h) / dtau
            _foh_control(u0, u1, lam_plus, u)
            _sens_rhs(xt, Mt, u, 1.0 - lam_plus, lam_plus, sigma, g, alpha_m, r_T, J, J_inv, fx, A, B, dx, dM)
            _axpy(acc_x, acc_M, _RK4_W[st], dx, dM, acc_x, acc_M)
            if st < 3:
                _axpy(x, M, _RK4_NEXT[st] * h, dx, dM, xt, Mt)
        _axpy(x, M, h / 6, acc_x, acc_M, x, M)
        s += h


@_jit
def _state_interval(x, u0, u1, sigma, dtau, substeps, g, alpha_m, r_T, J, J_inv):
    """RK4 of x (14,) alone over one interval, in place (f without the |T| floor)."""
    h = dtau / substeps
    dx, xt, acc = np.empty(N_STATE), np.empty(N_STATE), np.empty(N_STATE)
    u = np.empty(N_CONTROL)
    s = 0.0
    for _ in range(substeps):
        acc[:] = 0.0
        xt[:] = x
        for st in range(4):
            lam_plus = (s + _RK4_C[st] * h) / dtau
            _foh_control(u0, u1, lam_plus, u)
            f_node(xt, u, g, alpha_m, r_T, J, J_inv, dx)
            for i in range(N_STATE):
                dx[i] *= sigma
                acc[i] += _RK4_W[st] * dx[i]
                xt[i] = x[i] + _RK4_NEXT[st] * h * dx[i]
        for i in range(N_STATE):
            x[i] += h / 6 * acc[i]
        s += h


# ---------------------------------------------------------------------------------------
# all intervals
# ---------------------------------------------------------------------------------------

@_jit
def foh_discretize(X, U, sigma, substeps, g, alpha_m, r_T, J, J_inv):
    """M = [Phi, P_B, P_C, P_S] (K-1, 14, 21), x_end (K-1, 14) and z (K-1, 14) about the
    reference X (14 x K), U (3 x K), sigma; see discretize.py for the meaning."""
    n = X.shape[1] - 1
    dtau = 1.0 / n
    Ms = np.zeros((n, N_STATE, N_SENS))
    x_end = np.empty((n, N_STATE))
    z = np.empty((n, N_STATE))
    for k in range(n):
        x, M = x_end[k], Ms[k]  # integrated in place
        x[:] = X[:, k]
        for i in range(N_STATE):
            M[i, i] = 1.0
        u0, u1 = U[:, k].copy(), U[:, k + 1].copy()
        _sens_interval(x, M, u0, u1, sigma, dtau, substeps, g, alpha_m, r_T, J, J_inv)
        _offset(X[:, k], u0, u1, sigma, x, M, z[k])
    return Ms, x_end, z


@_jit
def _offset(xk, u0, u1, sigma, x_end, M, z):
    """z = x_end - A xk - B u0 - C u1 - S sigma (the affine term of the interval's model)."""
    for i in range(N_STATE):
        ax = 0.0
        for j in range(N_STATE):
            ax += M[i, j] * xk[j]
        bu = 0.0
        cu = 0.0
        for j in range(N_CONTROL):
            bu += M[i, COL_B + j] * u0[j]
            cu += M[i, COL_C + j] * u1[j]
        z[i] = x_end[i] - ax - bu - cu - M[i, COL_S] * sigma


@_jit
def foh_propagate(X, U, sigma, substeps, g, alpha_m, r_T, J, J_inv):
    """Each node state of X (14 x K) propagated alone to the end of its interval (K-1, 14)."""
    n = X.shape[1] - 1
    dtau = 1.0 / n
    x_end = np.empty((n, N_STATE))
    for k in range(n):
        x_end[k] = X[:, k]
        _state_interval(x_end[k], U[:, k].copy(), U[:, k + 1].copy(), sigma, dtau, substeps,
                        g, alpha_m, r_T, J, J_inv)
    return x_end


@_jit
def foh_rollout(X, U, sigma, substeps, g, alpha_m, r_T, J, J_inv):
    """The chain x_k+1 = F(x_k, u_k, u_k+1) + d_k (14 x K): X holds node 0's state and, in
    columns 1..K-1, the residuals d_k, except that column K-1's rows 0..12 (r, v, q, omega) are
    the final state itself, kept as it is; its mass is the chain's (torch_dynamics.rollout)."""
    K = X.shape[1]
    dtau = 1.0 / (K - 1)
    out = np.empty((N_STATE, K))
    x = X[:, 0].copy()
    out[:, 0] = x
    for k in range(K - 1):
        _state_interval(x, U[:, k].copy(), U[:, k + 1].copy(), sigma, dtau, substeps, g, alpha_m, r_T, J, J_inv)
        for i in range(N_STATE):
            x[i] += X[i, k + 1]
        out[:, k + 1] = x
    for i in range(N_STATE - 1):
        out[i, K - 1] = X[i, K - 1]
    return out
