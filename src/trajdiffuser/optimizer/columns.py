"""Columns of the discretization's sensitivity matrix M = [Phi, P_B, P_C, P_S] (14 x 21),
in a module of their own so that reading them loads neither numba nor the kernels."""

from ..layout import N_CONTROL, N_STATE

N_SENS = N_STATE + 2 * N_CONTROL + 1  # columns of M = [Phi, P_B, P_C, P_S]
COL_B, COL_C, COL_S = N_STATE, N_STATE + N_CONTROL, N_STATE + 2 * N_CONTROL  # first column of each
