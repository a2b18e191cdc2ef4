"""A trial log split into phases by its logged commands: spirals (one (a0, Δa) pair under law
11 or 22), constant-command phases (circles, which measure the current) and the rest (idle,
manual, transit). Each spiral is then calibrated on its own, with the current from the
trial's constant-command phases shared by all of them.

Works on the canonical table; knows no file formats.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from .calibrate import Calibration, calibrate, rows_between
from .current import Current, current_from_circles
from .errors import EstimationError, TooLittleData

MIN_SPIRAL_RUNS = 6  # three switches each way: less is a manoeuvre, not a spiral
MIN_CONSTANT_S = 30.0
TWIN = -1e9  # the held "value" of samples with the starboard thruster on


@dataclass(frozen=True)
class Phase:
    kind: str  # "spiral", "constant" or "other"
    start: float  # s, the first command sample of the phase
    end: float  # s, the first command sample of the next phase (or the log's end)
    levels: tuple[float, ...]  # (lo, hi) for a spiral, (value,) for a constant phase

    @property
    def a0(self) -> float | None:
        return (self.levels[0] + self.levels[1]) / 2 if self.kind == "spiral" else None

    @property
    def da(self) -> float | None:
        return (self.levels[1] - self.levels[0]) / 2 if self.kind == "spiral" else None


def _runs(t: np.ndarray, a: np.ndarray):
    """Run-length encoding of the held command: (value, start time, index of first sample)."""
    ok = np.isfinite(a)
    t, a = t[ok], np.round(a[ok], 2)
    if a.size == 0:
        return np.zeros(0), np.zeros(0)
    change = np.r_[True, a[1:] != a[:-1]]
    return a[change], t[change]


def split_phases(t: np.ndarray, a_p: np.ndarray, a_s: np.ndarray | None = None) -> list[Phase]:
    """Phases in time order covering the commanded part of the log.

    A spiral is a maximal sequence of at least MIN_SPIRAL_RUNS command runs alternating
    between two values; a phase change is where the pair changes. A run held for at least
    MIN_CONSTANT_S (starboard off) is a constant-command phase. Everything else is 'other'."""
    a = np.asarray(a_p, float).copy()
    if a_s is not None:  # both thrusters working (a transit): a value of its own, so runs break there
        a[np.abs(np.nan_to_num(np.asarray(a_s, float), nan=0.0)) > 0] = TWIN
    vals, starts = _runs(np.asarray(t, float), a)
    if vals.size == 0:
        return []
    t_end = float(np.asarray(t, float)[np.isfinite(np.asarray(a_p, float))][-1])
    ends = np.r_[starts[1:], t_end]
    out: list[Phase] = []
    i, n = 0, vals.size
    while i < n:
        # the longest alternation of two values starting at run i
        j = i + 1
        if j < n and vals[i] != TWIN and vals[j] != TWIN:
            pair = {vals[i], vals[j]}
            j += 1
            while j < n and vals[j] in pair and vals[j] != vals[j - 1]:
                j += 1
        if j - i >= MIN_SPIRAL_RUNS and vals[i] != vals[i + 1]:
            lo, hi = sorted((float(vals[i]), float(vals[i + 1])))
            out.append(Phase("spiral", float(starts[i]), float(ends[j - 1]), (lo, hi)))
            i = j
            continue
        v = float(vals[i])
        kind = "constant" if v > 0 and v != TWIN and ends[i] - starts[i] >= MIN_CONSTANT_S else "other"
        if kind == "other" and out and out[-1].kind == "other":
            out[-1] = Phase("other", out[-1].start, float(ends[i]), ())
        else:
            out.append(Phase(kind, float(starts[i]), float(ends[i]), (v,) if kind == "constant" else ()))
        i += 1
    return out


@dataclass
class PhaseResult:
    phase: Phase
    calibration: Calibration | None
    reason: str | None  # why there is no calibration


@dataclass
class TrialCalibration:
    phases: list[PhaseResult]  # the spiral phases, in time order
    current: Current | None
    current_source: str
    all_phases: list[Phase] = None  # every phase: spirals, constant commands, the rest


def trial_current(df: pd.DataFrame, phases: list[Phase]) -> Current | None:
    """The current from every constant-command phase of the trial, pooled (per-turn centroids,
    one drift with an offset per phase)."""
    t = df.t.to_numpy(float)
    idx = []
    for p in phases:
        if p.kind == "constant":
            i, j = np.searchsorted(t, [p.start, p.end])
            if j - i > 10:
                idx.append((int(i), int(j)))
    if not idx:
        return None
    psi = df.psi.to_numpy(float)
    ok = np.isfinite(psi)
    psi_u = np.interp(t, t[ok], np.unwrap(psi[ok]))
    return current_from_circles(t, df.x.to_numpy(float), df.y.to_numpy(float), psi_u, idx)


def calibrate_trial(df: pd.DataFrame, axis: float | None = None) -> TrialCalibration:
    """Every spiral phase calibrated on its own window, with the trial's current."""
    if "a_p" not in df.columns or not np.any(np.isfinite(df.a_p.to_numpy(float))):
        raise EstimationError("the log has no thruster commands (a_p): phases are found from the commands; "
                              "map them with --topic port=TOPIC")
    a_s = df.a_s.to_numpy(float) if "a_s" in df.columns else None
    phases = split_phases(df.t.to_numpy(float), df.a_p.to_numpy(float), a_s)
    current = trial_current(df, phases)
    source = (f"from {current.turns} turns in the trial's constant-command phases, shared by every spiral"
              if current is not None else "none measured: no constant-command phase of two turns or more")
    results = []
    for p in phases:
        if p.kind != "spiral":
            continue
        try:
            cal = calibrate(df, p.start, p.end - 1e-6, axis=axis, current=current if current is not None else False)
            results.append(PhaseResult(p, cal, None))
        except TooLittleData as exc:
            results.append(PhaseResult(p, None, str(exc)))
        except EstimationError as exc:
            results.append(PhaseResult(p, None, str(exc)))
    return TrialCalibration(results, current, source, phases)


def phase_json(r: PhaseResult) -> dict:
    p = r.phase
    head = {"start_s": p.start, "end_s": p.end, "a0": p.a0, "da": p.da}
    if r.calibration is None:
        return {**head, "delta_psi_deg": None, "reason": r.reason}
    return {**head, **r.calibration.to_json(), "reason": None}


__all__ = ["Phase", "split_phases", "calibrate_trial", "TrialCalibration", "PhaseResult", "phase_json",
           "tested_level_pairs", "trial_in_window", "tested_calibrations"]


def tested_level_pairs(df) -> list[tuple[float, float]]:
    """The (a0, Δa) pairs a log's spirals ran at: what a model fitted to it has seen, so what
    `levels` may call tested (anything else is the model's extrapolation)."""
    if "a_p" not in df.columns or not np.any(np.isfinite(df.a_p.to_numpy(float))):
        return []
    ph = split_phases(df.t.to_numpy(float), df.a_p.to_numpy(float),
                      df.a_s.to_numpy(float) if "a_s" in df.columns else None)
    out = []
    for p in ph:
        if p.kind == "spiral" and (p.a0, p.da) not in out:
            out.append((float(p.a0), float(p.da)))
    return out



def trial_in_window(df: pd.DataFrame, t_from: float | None = None, t_to: float | None = None,
                    axis: float | None = None) -> TrialCalibration | None:
    """The window's spiral phases calibrated one by one when it holds more than one level pair;
    None when it holds one (the single-spiral calibration applies) or no commands."""
    if "a_p" not in df.columns or not np.any(np.isfinite(df.a_p.to_numpy(float))):
        return None
    w = rows_between(df, t_from, t_to)
    phases = split_phases(w.t.to_numpy(float), w.a_p.to_numpy(float),
                          w.a_s.to_numpy(float) if "a_s" in w.columns else None)
    if sum(p.kind == "spiral" for p in phases) < 2:
        return None
    return calibrate_trial(w, axis=axis)


def _current_json(c: Current | None) -> dict | None:
    return None if c is None else {"n": c.n, "e": c.e, "se_n": c.se_n, "se_e": c.se_e, "df": c.df}


def tested_calibrations(df: pd.DataFrame) -> dict | None:
    """What a log's spirals measured directly, for the model fitted to it (`levels` conditions
    the model's uncertainty on it): each calibrated spiral phase's Δψ, V_f, their intervals and
    its drift's course over the ground, and the current they share, with its standard errors
    (its error moves every phase's drift alike). None when no phase calibrates: a log that is
    not a trial leaves the model as its fit gave it."""
    try:
        trial = trial_in_window(df)
        if trial is not None:
            cals = [r.calibration for r in trial.phases if r.calibration is not None]
            current = trial.current
        else:
            c = calibrate(df)
            cals, current = [c], c.current
    except (EstimationError, TooLittleData, ArithmeticError, ValueError):
        return None
    phases = [{"a0": c.a0, "da": c.da, "delta_psi_deg": math.degrees(c.delta_psi),
               "delta_psi_ci_deg": [math.degrees(v) for v in c.delta_psi_ci], "v_f": c.v_f, "v_f_ci": list(c.v_f_ci),
               "course_deg": math.degrees(c.course)} for c in cals if c.a0 is not None and c.da is not None]
    return {"phases": phases, "current": _current_json(current)} if phases else None
