"""The vehicle model of the paper (eqs. 1-6), its control laws and a fast RK4 simulator.

`sim` knows nothing of log formats or CLIs: it takes parameters and laws, returns tables.
"""
from .analysis import Equilibrium, LimitCycle, d_max, effective_switches, equilibrium, limit_cycle
from .laws import CommandLaw, ConstantLaw, DirectionLaw, HomingLaw, Mission, NominalLaw
from .params import MEDUSA, PARAM_NAMES, VehicleParams
from .simulate import BatchResult, Scenario, simulate, simulate_batch

__all__ = [
    "MEDUSA", "PARAM_NAMES", "VehicleParams",
    "ConstantLaw", "DirectionLaw", "HomingLaw", "NominalLaw", "CommandLaw", "Mission",
    "simulate", "simulate_batch", "Scenario", "BatchResult",
    "equilibrium", "Equilibrium", "effective_switches", "limit_cycle", "LimitCycle", "d_max",
]
