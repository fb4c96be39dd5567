"""endonav.agents: TD-MPC2 (MPPI, adaptive horizon, LSTM embedder, task embeddings), SAC with
an LSTM embedder, and replay buffers that are saved in a chunked, checksummed array format and
fused from disk. Knows nothing of vessels: any Gymnasium vector environment will do."""

from .buffer import BufferFileError, ReplayBuffer, SequenceBatch, fuse, read_manifest
from .checkpoint import CheckpointError, load_state, save_state
from .config import MODEL_SIZES, SACConfig, TDMPC2Config
from .planner import adaptive_horizon, mppi_return, mppi_update, plan, sigma_bar_of
from .sac import SAC
from .tdmpc2 import TDMPC2
from .world_model import WorldModel

__all__ = [
    "MODEL_SIZES",
    "SAC",
    "TDMPC2",
    "BufferFileError",
    "CheckpointError",
    "ReplayBuffer",
    "SACConfig",
    "SequenceBatch",
    "TDMPC2Config",
    "WorldModel",
    "adaptive_horizon",
    "fuse",
    "load_state",
    "mppi_return",
    "mppi_update",
    "plan",
    "read_manifest",
    "save_state",
    "sigma_bar_of",
]
