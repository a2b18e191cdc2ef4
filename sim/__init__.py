"""The vehicle model of the paper (eqs. 1-6), its control laws and a fast RK4 simulator.

`sim` knows nothing of log formats or CLIs: it takes parameters and laws, returns tables.

Threads: numba's OpenMP layer spins its idle threads by default, so on a 2-core machine with
the other core busy a parallel batch waited for a spinning thread to be scheduled, and the
fit ran slower on 2 threads than on 1 (8.2 s against 6.3 s, benchmarks/bench_threads.py).
With OMP_WAIT_POLICY=passive idle threads sleep; set here, before the OpenMP runtime starts,
unless the user set it. Results are identical on any number of threads.
"""
import os as _os

_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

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
