"""The fitted model's uncertainty conditioned on what its trial measured directly: the
calibrated Δψ and V_f at the level pairs the trial ran.

The fit's covariance comes from the curvature of its chi-square over segments of the log.
Along directions the segments hardly feel (the arm against the yaw damping, a small
difference of two large masses) it leaves the closed-loop drift free to move by degrees,
while the trial's spirals measured that drift over many periods. Conditioning the
parameters on those calibrations (a Gaussian update in the fit's whitened coordinates: the
minimum of the fit's quadratic plus the calibrations' squares, and the covariance from
secants over the posterior's own spread) moves the model to agree with its own trial where
the trial ran, and narrows what the calibrations pin down.

Tried and not kept: weighing each draw by its exact agreement with the calibrations against
the linearised one (importance sampling). On curved posteriors 2-4 of 100 draws kept any
weight, which left whole tables without an interval; the secants over the posterior's spread
made the weights unnecessary (bench_levels_coverage: 95-100 % coverage without them).
A model that disagrees with its own trial beyond both uncertainties is left as the fit gave
it, and said to be no model to load values from (a fit in a wrong basin gave Δψ 32° and V_f
55 % off at the pairs its trial ran, with intervals that excluded the truth).

Knows no file formats: parameters, covariance and calibrations (dicts as `calibrate` writes
them) in; parameters, covariance and a summary out.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from sim import VehicleParams
from sim.analysis import limit_cycles

from .levels import DPSI_MODEL_SD_DEG, VF_MODEL_SD, _wrap_deg, drawable
from .smoothing import t_quantile

# The model's own systematic error (levels.DPSI_MODEL_SD_DEG, VF_MODEL_SD) stands beside each
# calibration's: a model cannot be made to agree with its trial more closely than that.
STEP_SD = 0.05  # the Jacobian's step, in the fit's standard deviations (see _Model.jacobian)
MAX_ITERATIONS = 6
SECANT_ITERATIONS = 3
GATE_P = 0.001  # a model further from its trial's calibrations than chi-square's 99.9 % disagrees with it


@dataclass(frozen=True)
class Conditioned:
    params: VehicleParams
    log_cov: dict | None  # names, matrix, dof: the parameters the draws vary
    pairs: list[tuple[float, float]]  # the calibrated pairs it was conditioned on
    before: list[dict]  # per pair: the model's Δψ and V_f before and after, and the calibration's
    note: str | None  # why it was not conditioned, when it was not
    disagrees: bool = False  # the model and its own trial's calibrations are beyond both uncertainties


def _observations(tested: dict):
    """(pairs, y, R) from a model file's `tested_calibrations`: Δψ [deg] and log V_f per
    calibrated pair with a finite interval, and their covariance. Each calibration's interval
    holds its drift's error and the shared current's; the current's part is common to every
    phase (one circle phase's error moved three phases' V_f by -2.1 to -2.9 % together), so it
    enters R as one term across them, the rest per phase, and the model's own error beside.
    Raises ValueError without a usable calibration under a measured current."""
    cur = tested.get("current") if isinstance(tested, dict) else None
    if not isinstance(cur, dict):
        raise ValueError("its trial measured no current, so they hold whatever current there was, and the model "
                         "the current its fit put there; a constant-command phase of two turns or more in the trial "
                         "would separate the two")
    se = np.array([float(cur["se_n"]), float(cur["se_e"])])
    if not np.all(np.isfinite(se) & (se >= 0)):
        raise ValueError(f"the trial's current has no standard errors ({cur!r})")
    q = t_quantile(0.975, max(float(cur.get("df") or 1), 1.0)) / 1.959964
    Sc = np.diag((q * se) ** 2)
    pairs, y, G, var = [], [], [], []
    for c in tested.get("phases") or []:
        try:
            a0, da, d, v, course = (float(c[k]) for k in ("a0", "da", "delta_psi_deg", "v_f", "course_deg"))
            dlo, dhi = (float(x) for x in c["delta_psi_ci_deg"])
            vlo, vhi = (float(x) for x in c["v_f_ci"])
        except (KeyError, TypeError, ValueError):
            continue
        if not all(math.isfinite(x) for x in (a0, da, d, v, course, dlo, dhi, vlo, vhi)) or not (
                v > 0 and dhi > dlo and vhi > vlo) or (a0, da) in pairs:
            continue
        pairs.append((a0, da))
        y += [d, math.log(v)]
        cr = math.radians(course)
        g = np.array([[math.degrees(math.sin(cr) / v), -math.degrees(math.cos(cr) / v)],  # Δψ [deg] per m/s
                      [-math.cos(cr) / v, -math.sin(cr) / v]])  # log V_f per m/s of current (N, E)
        G.append(g)
        total = np.array([((dhi - dlo) / 2 / 1.959964) ** 2, ((vhi - vlo) / 2 / 1.959964 / v) ** 2])
        shared = np.einsum("ij,jk,ik->i", g, Sc, g)
        var.append(np.maximum(total - shared, 0.1 * total) + np.array([DPSI_MODEL_SD_DEG, VF_MODEL_SD]) ** 2)
    if not pairs:
        raise ValueError("no calibrated pair with finite intervals")
    G = np.vstack(G)
    return pairs, np.asarray(y), G @ Sc @ G.T + np.diag(np.concatenate(var))


class _Model:
    """The limit cycles at the calibrated pairs of the parameters θ̂ + L z, z in the fit's
    whitened coordinates."""

    def __init__(self, params, names, C, pairs, rate):
        w, V = np.linalg.eigh((C + C.T) / 2)
        big = w > 1e-12 * max(float(w.max()), 1e-300)
        self.L = V[:, big] * np.sqrt(w[big])
        self.params, self.names, self.pairs, self.rate = params, names, pairs, rate
        self.base = params.to_dict()

    def at(self, z) -> VehicleParams:
        th = self.L @ z
        return dataclasses.replace(self.params, **{k: self.base[k] * math.exp(th[i]) for i, k in enumerate(self.names)})

    def outputs(self, zs, rate="trial") -> np.ndarray:
        runs = [(self.at(z), a0, da) for z in zs for a0, da in self.pairs]
        return _outputs(limit_cycles(runs, controller_rate=self.rate if rate == "trial" else rate), len(self.pairs))

    def jacobian(self, z, V=None):
        """The outputs' Jacobian at z by central differences along the columns of V (±STEP_SD
        in each whitened direction by default), under a continuous controller: a discrete
        one's limit cycle moves by tenths of a degree with its tick phase, which a small step
        would magnify into the slope."""
        d = self.L.shape[1]
        V = np.eye(d) * STEP_SD if V is None else V
        out = self.outputs([z + V[:, j] for j in range(d)] + [z - V[:, j] for j in range(d)], rate=None)
        diff = out[:d] - out[d:]
        diff[:, 0::2] = _wrap_deg(diff[:, 0::2])
        D = np.where(np.isfinite(diff), diff / 2, 0.0).T  # per unit of each column of V
        return D @ np.linalg.pinv(V)


def _outputs(cyc, m) -> np.ndarray:
    """(runs / m, 2 m): Δψ [deg] and log V_f of limit cycles, m pairs a row."""
    out = np.empty((len(cyc) // m, 2 * m))
    for k, c in enumerate(cyc):
        i, j = divmod(k, m)
        out[i, 2 * j] = math.degrees(c.delta_psi)
        out[i, 2 * j + 1] = math.log(c.v_f) if c.v_f > 0 else math.nan
    return out


def _exp(v) -> float | None:
    return float(math.exp(v)) if math.isfinite(v) else None


def _residual(y, h):
    r = y - h
    r[..., 0::2] = _wrap_deg(r[..., 0::2])
    return r


def _posterior_mode(model, y, Rinv, h0, H0):
    """The minimum of |z|² + r(z)' R⁻¹ r(z) by scipy's trust-region least squares, from z = 0
    where the outputs are h0 and their Jacobian H0 (a Gauss-Newton step overshoots along a
    direction whose effect grows faster than its slope: one went from chi-square 8.2 to 105).
    Returns z, h(z) and the Jacobian there."""
    from scipy.optimize import least_squares

    W = np.linalg.cholesky(Rinv).T  # r' R⁻¹ r = |W r|²
    z0 = np.zeros(model.L.shape[1])
    memo = {z0.tobytes(): H0}

    def jacobian(z):
        key = z.tobytes()
        if key not in memo:
            memo.clear()
            memo[key] = model.jacobian(z)
        return memo[key]

    def fun(z):
        return np.r_[z, W @ _residual(y, model.outputs([z])[0])]

    f0 = np.r_[z0, W @ _residual(y, h0)]
    try:
        sol = least_squares(fun, z0, jac=lambda z: np.vstack([np.eye(z.size), -W @ jacobian(z)]), method="trf",
                            max_nfev=MAX_ITERATIONS * 5, xtol=1e-4, ftol=1e-4)
        z = sol.x if 2 * sol.cost < float(f0 @ f0) else z0
    except (ValueError, np.linalg.LinAlgError):
        z = z0
    if not z.any():
        return z0, h0, H0
    return z, model.outputs([z])[0], jacobian(z)


def _statistical_linearisation(model, z, H, Rinv):
    """The Jacobian as secants over the posterior's own spread, iterated: central differences
    ±1 sd along each principal axis of the posterior the last Jacobian gives. A direction
    whose effect grows faster than its slope (one read 0.1°, 2.2° and 9.1° per prior sd at
    steps of 0.05, 0.5 and 1 sd) is underrated by its local slope, and its draws then
    disagree with the trial they were conditioned on (weighed by that agreement, 2 of 100
    kept any weight); the secant over the posterior's own width counts it as the draws will
    meet it."""
    for _ in range(SECANT_ITERATIONS):
        P = np.linalg.inv(H.T @ Rinv @ H + np.eye(z.size))
        s, U = np.linalg.eigh((P + P.T) / 2)
        H = model.jacobian(z, U * np.sqrt(np.clip(s, STEP_SD**2, None)))
    return H


def condition(params: VehicleParams, stderr: dict, log_cov: dict | None, tested: dict,
              controller_rate: float | None) -> Conditioned | None:
    """The parameters and covariance given the trial's calibrations (`tested`, as
    phases.tested_calibrations gives them), or None without a covariance to condition; a
    Conditioned with a note and the fit's own parameters when the calibrations cannot be used
    or disagree with the model."""
    drawn = drawable(params, stderr, log_cov)
    if drawn is None or not drawn[0]:
        return None
    names, C = drawn
    try:
        pairs, y, R = _observations(tested)
    except (ValueError, TypeError, KeyError) as exc:
        return Conditioned(params, log_cov, [], [], f"not conditioned on the trial's calibrations: {exc}")
    model = _Model(params, names, C, pairs, controller_rate)
    if model.L.shape[1] == 0:
        return None
    h0 = model.outputs([np.zeros(model.L.shape[1])])[0]
    summary = [{"a0": a0, "da": da, "calibrated_deg": float(y[2 * i]), "calibrated_v_f": math.exp(y[2 * i + 1]),
                "model_deg": float(h0[2 * i]), "model_v_f": _exp(h0[2 * i + 1])} for i, (a0, da) in enumerate(pairs)]
    missing = [f"{a0:g}/{da:g}" for i, (a0, da) in enumerate(pairs) if not np.isfinite(h0[2 * i: 2 * i + 2]).all()]
    if missing:  # the trial spiralled there and the model does not: it is not this vehicle's model
        return Conditioned(params, log_cov, pairs, summary,
                           f"the model has no limit cycle at {', '.join(missing)}, where its own trial spiralled: no "
                           "value to load from it; fit it again (a longer log, --arm if the geometry is known)",
                           disagrees=True)
    H0 = model.jacobian(np.zeros(model.L.shape[1]))
    r0 = _residual(y, h0)
    d2 = float(r0 @ np.linalg.solve(H0 @ H0.T + R, r0))
    from scipy.special import chdtri

    if not r0.size or d2 > chdtri(r0.size, GATE_P):
        return Conditioned(params, log_cov, pairs, summary,
                           f"the model disagrees with its own trial's calibrations at the {len(pairs)} tested pair(s) "
                           f"beyond both uncertainties (chi-square {d2:.0f} on {r0.size}): no value to load from it; "
                           "fit it again (a longer log, --arm if the geometry is known); the checks say where",
                           disagrees=True)
    Rinv = np.linalg.inv(R)
    z, h1, H = _posterior_mode(model, y, Rinv, h0, H0)
    for i, row in enumerate(summary):
        row["conditioned_deg"], row["conditioned_v_f"] = float(h1[2 * i]), _exp(h1[2 * i + 1])
    H = _statistical_linearisation(model, z, H, Rinv)
    A = H.T @ Rinv @ H + np.eye(z.size)
    post = model.at(z)
    C_post = model.L @ np.linalg.inv(A) @ model.L.T
    out = {"names": names, "matrix": C_post.tolist(), "dof": (log_cov or {}).get("dof")}
    return Conditioned(post, out, pairs, summary, None)
