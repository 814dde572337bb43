"""The dataset of solved problems: generation (local pool or Ray), the Zarr store, readers."""

from .generate import GenerateConfig, GenerateSummary, Interrupted, generate
from .guesses import GuessedTasks, InitialGuesses
from .records import PROBLEM_COLUMNS, STATUS_CODES
from .store import StoreError, TrajectoryStore

__all__ = ["generate", "GenerateConfig", "GenerateSummary", "Interrupted", "InitialGuesses", "GuessedTasks",
           "TrajectoryStore", "StoreError", "PROBLEM_COLUMNS", "STATUS_CODES"]
