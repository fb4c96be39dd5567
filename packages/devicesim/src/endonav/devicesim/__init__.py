"""endonav.devicesim: Warp Cosserat-rod simulation of a guidewire inside a catheter inside a
vasculature, batched over many environments (one patient each) on the GPU or the CPU."""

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

__all__ = [
    "CATALOGUE", "CONTROL_DT", "GUIDEWIRE_0035", "MP_CATHETER_0441", "Control", "DeviceSpec",
    "Model", "ModelBuilder", "SolverConfig", "SolverCosseratDirect", "State", "TipArc",
    "TubeSet", "build_grid", "centerline_path", "device", "relax_envs", "reset_envs",
    "smooth_path",
]
