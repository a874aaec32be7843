"""Building the controllers of the modes (:mod:`tank_plant.modes`): the one place that
maps a mode's name to its class; waiting until their solvers run compiled."""
from __future__ import annotations

from collections.abc import Mapping

from tank_mpc.base import RecedingHorizonController
from tank_mpc.lmpc import LMPC
from tank_mpc.ltv import LTVMPC
from tank_mpc.nmpc import NMPC
from tank_mpc.settings import MPCSettings
from tank_plant.model import TankParameters
from tank_plant.modes import MODES, design_model


#: mode -> (params, settings, nmpc_solver) -> controller
BUILDERS = {
    "nmpc": lambda params, settings, nmpc_solver: NMPC(params, settings, solver=nmpc_solver),
    "lmpc": lambda params, settings, nmpc_solver: LMPC(params, settings),
    "ltv": lambda params, settings, nmpc_solver: LTVMPC(params, settings),
}


def make_controller(mode: str, params: TankParameters, settings: MPCSettings,
                    nmpc_solver: str = "sqp") -> RecedingHorizonController:
    """The controller of ``mode`` (``nmpc_solver``: the NLP solver of the NMPC)."""
    design_model(mode)
    return BUILDERS[mode](params, settings, nmpc_solver)


def make_controllers(params: TankParameters, settings: MPCSettings,
                     nmpc_solver: str = "sqp") -> dict[str, RecedingHorizonController]:
    """One controller per mode, so a switch or a fallback needs no build."""
    return {mode: make_controller(mode, params, settings, nmpc_solver) for mode in MODES}


def wait_compiled(controllers: Mapping[str, RecedingHorizonController], timeout: float | None = None) -> list[str]:
    """Wait until every controller's solver functions run compiled (each at most ``timeout``
    s); the modes whose solver still runs in-process (no C compiler, or a compile failed)."""
    return [mode for mode, controller in controllers.items() if not controller.wait_compiled(timeout)]
