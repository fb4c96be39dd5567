"""endonav.devicesim: Warp Cosserat-rod simulation of a guidewire inside a catheter inside a
vasculature, batched over many environments (one patient each) on the GPU or the CPU.

Importing the package registers the Gymnasium id ``endonav/Navigation-v0`` (by an entry-point
string: :mod:`endonav.devicesim.env` is imported only when an environment is made)::

    import gymnasium as gym
    import endonav.devicesim

    env = gym.make("endonav/Navigation-v0")     # synthetic patient 0, split "train", CPU

``gym.make`` passes its keyword arguments to :class:`endonav.devicesim.env.NavEnv`:
``patients`` (a sequence of ``NavPatient``; default synthetic patient 0), ``split``
("train", "eval" or "test"), ``seed``, ``config`` (``NavConfig``), ``device`` ("cpu" or
"cuda[:i]") and ``configurations`` (dicts with ``vasculature`` and ``task``; default every
task of every patient), besides Gymnasium's own (``max_episode_steps``,
``disable_env_checker``, ...).
"""

import gymnasium as gym

from endonav.devicesim.devices import (
    CATALOGUE,
    GUIDEWIRE_0035,
    MP_CATHETER_0441,
    DeviceSpec,
    TipArc,
    device,
)
from endonav.devicesim.model import Control, Model, ModelBuilder, State
from endonav.devicesim.paths import smooth_path
from endonav.devicesim.solver import (
    CONTROL_DT,
    SolverConfig,
    SolverCosseratDirect,
    centerline_path,
    relax_envs,
    reset_envs,
)
from endonav.devicesim.vessels import TubeSet, build_grid

NAVIGATION_ID = "endonav/Navigation-v0"

if NAVIGATION_ID not in gym.registry:
    gym.register(id=NAVIGATION_ID, entry_point="endonav.devicesim.env:NavEnv",
                 disable_env_checker=False)

__all__ = [
    "CATALOGUE", "NAVIGATION_ID", "CONTROL_DT", "GUIDEWIRE_0035", "MP_CATHETER_0441", "Control", "DeviceSpec",
    "Model", "ModelBuilder", "SolverConfig", "SolverCosseratDirect", "State", "TipArc",
    "TubeSet", "build_grid", "centerline_path", "device", "relax_envs", "reset_envs",
    "smooth_path",
]
