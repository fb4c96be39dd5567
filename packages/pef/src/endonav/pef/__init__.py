"""Progressive Experience Fusion (PEF): the fusion pyramid of Robertshaw et al., node training
with a fused initial replay, local and Ray executors, evaluation (SR, PT, PR, t-tests) and
reports. See the package README for the pyramid declaration and the environment interface."""

from .envs import EnvFactory, load_env_factory
from .pyramid import Dimension, Pyramid, PyramidNode

__all__ = ["Dimension", "EnvFactory", "Pyramid", "PyramidNode", "load_env_factory"]
