"""Control laws of the paper (11), (22), (23)-(24), plus the nominal and replay laws.

Each law is a frozen dataclass that encodes itself for the integrator as a code and a
parameter vector; the integrator in `sim._core` evaluates them. Angles in radians.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# Law codes understood by sim._core.
LAW_CONSTANT = 0
LAW_DIRECTION = 1
LAW_HOMING = 2
LAW_COMMANDS = 3
LAW_NOMINAL = 4
N_LAW_PARAMS = 8

SWITCHING_LAWS = (LAW_DIRECTION, LAW_HOMING)


def check_switching(a0: float, da: float) -> None:
    """Raise ValueError unless a0 ± da is a valid pair of forward commands."""
    if not (math.isfinite(a0) and math.isfinite(da)):
        raise ValueError("a0 and da must be finite")
    if da < 0:
        raise ValueError(f"da must be >= 0, got {da}")
    if da > a0:
        raise ValueError(f"da ({da}) must not exceed a0 ({a0}): the low command a0 - da would reverse the thruster")
    if a0 + da > 100:
        raise ValueError(f"a0 + da = {a0 + da} exceeds the command range of 100")


@dataclass(frozen=True)
class ConstantLaw:
    """Constant commands: the vehicle settles on a turning circle (Section III-A)."""

    a_p: float
    a_s: float = 0.0

    def encode(self) -> tuple[int, np.ndarray]:
        return LAW_CONSTANT, _pack(self.a_p, self.a_s)

    def describe(self) -> dict:
        return {"law": "constant", "a_p": self.a_p, "a_s": self.a_s}


@dataclass(frozen=True)
class DirectionLaw:
    """Law (22) written with its switching axis sigma = psi_r - dpsi [rad]:

        a_p = a0 + da * sign(sin(psi - sigma)).

    sigma = 0 is the paper's law (11). Use `DirectionLaw.toward` to aim at psi_r.
    """

    a0: float
    da: float
    axis: float = 0.0

    def __post_init__(self) -> None:
        check_switching(self.a0, self.da)

    @classmethod
    def toward(cls, a0: float, da: float, dpsi: float, psi_r: float) -> "DirectionLaw":
        """Law (22): drift toward course psi_r [rad] given the vehicle's offset dpsi [rad]."""
        return cls(a0=a0, da=da, axis=psi_r - dpsi)

    def encode(self) -> tuple[int, np.ndarray]:
        return LAW_DIRECTION, _pack(self.a0, self.da, self.axis)

    def describe(self) -> dict:
        return {"law": "direction", "a0": self.a0, "da": self.da, "axis_deg": math.degrees(self.axis)}


@dataclass(frozen=True)
class HomingLaw:
    """Homing law (23)-(24) toward target (N, E) [m] with offset estimate dpsi [rad]:

        psi_r = atan2(E_r - y, N_r - x),  a_p = a0 + da * sign(sin(psi + dpsi - psi_r)).
    """

    a0: float
    da: float
    dpsi: float
    target: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        check_switching(self.a0, self.da)
        object.__setattr__(self, "target", (float(self.target[0]), float(self.target[1])))

    def encode(self) -> tuple[int, np.ndarray]:
        return LAW_HOMING, _pack(self.a0, self.da, self.dpsi, self.target[0], self.target[1])

    def describe(self) -> dict:
        return {
            "law": "homing",
            "a0": self.a0,
            "da": self.da,
            "dpsi_deg": math.degrees(self.dpsi),
            "target": list(self.target),
        }


@dataclass(frozen=True)
class NominalLaw:
    """Twin-thruster transit before the fault: a PD heading controller around a surge command.

    The heading reference is `heading` [rad], or the line of sight to `waypoint` (N, E) when
    given. a_p = a_surge + d, a_s = a_surge - d with d = kp * e_psi - kd * r (e_psi wrapped).
    """

    a_surge: float = 50.0
    heading: float = 0.0
    waypoint: tuple[float, float] | None = None
    kp: float = 60.0
    kd: float = 40.0

    def encode(self) -> tuple[int, np.ndarray]:
        if self.waypoint is None:
            return LAW_NOMINAL, _pack(self.a_surge, 0.0, self.heading, 0.0, self.kp, self.kd)
        return LAW_NOMINAL, _pack(self.a_surge, 1.0, self.waypoint[0], self.waypoint[1], self.kp, self.kd)

    def describe(self) -> dict:
        d = {"law": "nominal", "a_surge": self.a_surge, "kp": self.kp, "kd": self.kd}
        if self.waypoint is None:
            d["heading_deg"] = math.degrees(self.heading)
        else:
            d["waypoint"] = list(self.waypoint)
        return d


@dataclass(frozen=True)
class CommandLaw:
    """Replay of logged commands with zero-order hold: a_p[i], a_s[i] hold from t[i] [s].

    Before t[0] the first command holds. Times must be strictly increasing.
    """

    t: np.ndarray
    a_p: np.ndarray
    a_s: np.ndarray | None = None

    def __post_init__(self) -> None:
        t = np.ascontiguousarray(self.t, dtype=np.float64)
        a_p = np.ascontiguousarray(self.a_p, dtype=np.float64)
        a_s = np.zeros_like(a_p) if self.a_s is None else np.ascontiguousarray(self.a_s, dtype=np.float64)
        if t.ndim != 1 or t.size == 0 or a_p.shape != t.shape or a_s.shape != t.shape:
            raise ValueError("CommandLaw needs equal-length, non-empty 1-D t, a_p and a_s")
        if np.any(np.diff(t) <= 0):
            raise ValueError("CommandLaw times must be strictly increasing")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(a_p)) and np.all(np.isfinite(a_s))):
            raise ValueError("CommandLaw arrays must be finite")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "a_p", a_p)
        object.__setattr__(self, "a_s", a_s)

    def encode(self) -> tuple[int, np.ndarray]:
        return LAW_COMMANDS, _pack()

    def describe(self) -> dict:
        return {"law": "commands", "samples": int(self.t.size), "t_first": float(self.t[0]), "t_last": float(self.t[-1])}


@dataclass(frozen=True)
class Mission:
    """A nominal phase that a starboard thruster fault ends at `fault_at` [s, simulation time].

    From the fault on, the starboard command is forced to 0 and `emergency` drives a_p.
    """

    nominal: object
    fault_at: float
    emergency: object = field(default=None)

    def __post_init__(self) -> None:
        if self.emergency is None:
            raise ValueError("Mission needs an emergency law")
        if isinstance(self.nominal, Mission) or isinstance(self.emergency, Mission):
            raise ValueError("Missions do not nest")
        if isinstance(self.nominal, CommandLaw) and isinstance(self.emergency, CommandLaw) and self.nominal is not self.emergency:
            raise ValueError("a Mission can replay one command sequence only")

    def describe(self) -> dict:
        return {
            "law": "mission",
            "fault_at": self.fault_at,
            "nominal": self.nominal.describe(),
            "emergency": self.emergency.describe(),
        }


def _pack(*values: float) -> np.ndarray:
    out = np.zeros(N_LAW_PARAMS, dtype=np.float64)
    out[: len(values)] = values
    return out
