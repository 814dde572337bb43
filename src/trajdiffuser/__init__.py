"""TrajDiffuser: compositional diffusion warm starts for 6-DoF powered-descent guidance."""

from .errors import ProblemError, UserError
from .layout import Trajectory
from .problem import Problem, StcAoa, sample_problem

__version__ = "0.1.0"  # the one version source: pyproject.toml reads it ([tool.setuptools.dynamic])

__all__ = ["Problem", "StcAoa", "sample_problem", "Trajectory", "ProblemError", "UserError", "__version__"]
