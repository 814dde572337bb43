"""TrajDiffuser: energy-parameterized diffusion over the 17 x K trajectory matrix (plus t_f)."""

from .checkpoint import ModelError, load_model, save_model
from .model import SampleResult, TrajDiffuser
from .networks import EnergyModel, NetConfig

__all__ = ["TrajDiffuser", "SampleResult", "EnergyModel", "NetConfig", "load_model", "save_model", "ModelError"]
