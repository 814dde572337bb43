"""The SCvx optimizer: discretization (FOH), the SOCP built once, the SCvx loop, its check."""

from .check import CheckReport, check_solution
from .scvx import STATUSES, Iteration, Settings, SolveResult, cold_start, prepare, solve

__all__ = ["solve", "prepare", "Settings", "SolveResult", "Iteration", "cold_start", "check_solution", "CheckReport", "STATUSES"]
