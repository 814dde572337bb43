"""The paper's evaluation: sample-quality metrics and figures, in physical units."""

from .metrics import group_violations, node_defects, straight_line_guess
from .samples import evaluate_samples

__all__ = ["evaluate_samples", "node_defects", "group_violations", "straight_line_guess"]
