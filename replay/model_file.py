"""Model files as `fit -o` writes them: the parameters, the current fitted with them, their
standard errors and covariance, and the (a0, Δa) pairs the log behind them ran at.

A bare parameter file ({"params": {...}}) holds only the parameters; 'medusa' names Table 2's
vehicle. Every field is checked: the file is input like any log."""
from __future__ import annotations

import json
import math
from pathlib import Path

from .errors import BadInputError

MAX_MODEL_BYTES = 1 << 20


def _is_named(spec: str) -> bool:
    return spec.lower() == "medusa"


def load_model(spec: str, option: str = "--model"):
    """(VehicleParams, current (N, E) in m/s or None) from 'medusa' or a model JSON file."""
    from sim import MEDUSA, VehicleParams

    if option == "--vehicle" and _is_named(spec):
        return MEDUSA, None
    path = Path(spec)
    if not path.exists():
        hint = "'medusa' or " if option == "--vehicle" else ""
        raise BadInputError(f"{option} {spec}: no such file (expected {hint}a model JSON written by `auv-replay fit -o`)")
    if not path.is_file():
        raise BadInputError(f"{option} {spec}: not a regular file")
    try:
        if path.stat().st_size > MAX_MODEL_BYTES:
            raise ValueError("larger than 1 MiB, not a model file")
        params = VehicleParams.load(path)
        data = json.loads(path.read_text())
    except RecursionError:
        raise BadInputError(f"{option} {path}: JSON nested too deeply to be a model file") from None
    except UnicodeDecodeError:
        raise BadInputError(f"{option} {path}: not a text (JSON) file") from None
    except (ValueError, OSError) as exc:
        raise BadInputError(f"{option} {path}: {exc}") from None
    return params, _fitted_current(data, option, path)


def _fitted_current(data, option: str, path: Path) -> tuple[float, float] | None:
    fitd = data.get("fit") if isinstance(data, dict) else None
    cur = fitd.get("current") if isinstance(fitd, dict) else None
    if not isinstance(cur, dict):
        return None
    try:
        current = (float(cur["n"]), float(cur["e"]))
    except (KeyError, TypeError, ValueError):
        raise BadInputError(f"{option} {path}: fit.current must be {{\"n\": m/s, \"e\": m/s}}, got {cur!r}") from None
    if not all(math.isfinite(c) and abs(c) <= 10 for c in current):
        raise BadInputError(f"{option} {path}: fit.current {cur!r} is not a current in m/s (finite, at most 10)")
    return current


def _data(spec: str):
    if _is_named(spec) or not Path(spec).is_file():
        return None
    return json.loads(Path(spec).read_text())


def tested_levels(spec: str) -> list[tuple[float, float]]:
    """The (a0, Δa) pairs the log behind a `fit -o` model ran at (none for 'medusa' or a bare
    parameter file)."""
    try:
        data = _data(spec)
        raw = data.get("tested_levels") if isinstance(data, dict) else None
        out = [(float(a), float(d)) for a, d in (raw or [])]
    except (ValueError, TypeError, OSError):
        return []
    return [p for p in out if all(math.isfinite(v) and 0 <= v <= 100 for v in p)]


MAX_TESTED_PHASES = 20  # a trial of more level pairs than this is conditioned on its first 20


def tested_calibrations(spec: str, option: str = "--model") -> dict | None:
    """What the spirals of the log behind a `fit -o` model measured at its tested pairs (None
    for 'medusa', a bare parameter file, or a model of a log that was no trial)."""
    data = _data(spec)
    tc = data.get("tested_calibrations") if isinstance(data, dict) else None
    if tc is None:
        return None
    phases = tc.get("phases") if isinstance(tc, dict) else None
    cur = tc.get("current") if isinstance(tc, dict) else None
    if not isinstance(phases, list) or not all(isinstance(p, dict) for p in phases) or not (
            cur is None or isinstance(cur, dict)):
        raise BadInputError(f"{option} {spec}: tested_calibrations must be {{\"phases\": [{{...}}], \"current\": "
                            "{...} or null}; write the model again with `auv-replay fit -o`")
    phases = phases[:MAX_TESTED_PHASES]
    for k, ph in enumerate(phases):
        bad = _phase_field_wrong(ph)
        if bad:
            raise BadInputError(f"{option} {spec}: tested_calibrations.phases[{k}].{bad}; write the model again with "
                                "`auv-replay fit -o`")
    return {"phases": phases, "current": cur}


def _phase_field_wrong(ph: dict) -> str | None:
    """What is wrong with one stored calibration (its field and why), or None."""
    def number(v) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    for name in ("a0", "da", "delta_psi_deg", "v_f", "course_deg"):
        if not number(ph.get(name)):
            return f"{name} must be a finite number, got {ph.get(name)!r}"
    for name in ("a0", "da"):
        if not 0 <= ph[name] <= 100:
            return f"{name} is a command in % (0 to 100), got {ph[name]!r}"
    for name in ("delta_psi_ci_deg", "v_f_ci"):
        ci = ph.get(name)
        if not (isinstance(ci, list) and len(ci) == 2 and all(number(v) for v in ci)):
            return f"{name} must be [low, high] in finite numbers, got {ci!r}"
    return None


def fit_unconverged(spec: str) -> bool:
    """Whether a `fit -o` file says its optimiser stopped before a minimum (creeping along a
    flat valley): its covariance then describes no minimum and bounds nothing."""
    data = _data(spec)
    fitd = data.get("fit") if isinstance(data, dict) else None
    return isinstance(fitd, dict) and fitd.get("converged") is False


def model_uncertainty(spec: str, option: str) -> tuple[dict, dict | None]:
    """The standard errors and the log-parameter covariance of a `fit -o` file (none for
    'medusa' or a bare parameter file)."""
    data = _data(spec)
    if data is None:
        return {}, None
    fitd = (data.get("fit") or {}) if isinstance(data, dict) else {}
    out = {}
    for k, v in (fitd.get("param_stderr") or {}).items():
        try:
            v = float(v)
        except (TypeError, ValueError):
            continue
        if math.isfinite(v) and v >= 0:
            out[k] = v
    cov = fitd.get("param_log_cov")
    if cov is not None and not _square_finite(cov):
        raise BadInputError(f"{option} {spec}: fit.param_log_cov must be {{\"names\": [...], \"matrix\": square, "
                            "finite}}; write the model again with `auv-replay fit -o`")
    return out, cov


def _square_finite(cov) -> bool:
    names, m = (cov.get("names"), cov.get("matrix")) if isinstance(cov, dict) else (None, None)
    try:
        return isinstance(names, list) and len(m) == len(names) and all(len(r) == len(names) for r in m) and \
            all(math.isfinite(float(v)) for r in m for v in r)
    except (TypeError, ValueError):
        return False
