"""The onboard table: for each command-level pair (a0, Δa) the model's limit cycle (Δψ, V_f,
period, turning radius, the spiral's excursion from its mean path), with 95 % intervals from
the model's uncertainty (parameter draws, all limit cycles in parallel batches), a
recommendation against a current, and the check of a model against a trial's calibrations.

Knows no file formats: parameters and standard errors in, rows out.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from sim import VehicleParams
from sim.analysis import limit_cycles

from .calibrate import MAX_DPSI_HALF_WIDTH_DEG  # a wider 95 % interval of Δψ is no value to load

QUANTITIES = ("delta_psi_deg", "v_f", "period_s", "turn_radius_m", "excursion_m")


def pairs(a0s, das) -> tuple[list[tuple[float, float]], list[tuple[float, float, str]]]:
    """The feasible pairs (Δa ≤ a0, a0 + Δa ≤ 100, Δa > 0) and the rest with why not."""
    ok, skipped = [], []
    for a0 in a0s:
        for da in das:
            if da <= 0:
                skipped.append((a0, da, "Δa must be positive"))
            elif da > a0:
                skipped.append((a0, da, "Δa above a0: the low command would reverse"))
            elif a0 + da > 100:
                skipped.append((a0, da, "a0 + Δa above 100 %"))
            else:
                ok.append((float(a0), float(da)))
    return ok, skipped


MAX_LOG_SD = 3.0  # a parameter known to within a factor e^3 = 20 (1 sd) or worse is held in the draws


def drawable(params: VehicleParams, stderr: dict[str, float], log_cov: dict | None):
    """(names, covariance of their logs) of the parameters the draws vary, from the fit's
    covariance, or None without a usable one. A parameter the fit could not identify is held,
    its row and column out: at its bound (no standard error: absent from `stderr`, or None
    there), or with a log whose standard deviation passes MAX_LOG_SD (its order of magnitude
    unknown: a fit's Y_vv of -0.003 ± 10 had a log variance of 1.3e7, and exp of a draw
    overflowed). The others are drawn from their covariance *given* the held ones at their
    values, not from their marginal one: a fit whose arm and yaw parameters trade off (log sd
    3.9 each) is held there, and the marginal draws of the rest broke the trade-offs the log
    had fixed, giving Δψ ±35-69° at the pairs the trial ran (±1-2° given the held ones)."""
    if not log_cov or not log_cov.get("names"):
        return None
    base = params.to_dict()
    names = [k for k in log_cov["names"] if k in base]
    C = np.asarray(log_cov["matrix"], float)
    if C.shape != (len(names), len(names)) or not np.all(np.isfinite(C)):
        return None
    keep = [i for i, k in enumerate(names) if (not stderr or stderr.get(k) is not None)
            and C[i, i] <= MAX_LOG_SD**2]
    held = [i for i in range(len(names)) if i not in keep]
    return [names[i] for i in keep], _given_held(C, keep, held)


def draw_params(params: VehicleParams, stderr: dict[str, float], n: int, seed: int,
                log_cov: dict | None = None) -> list[VehicleParams]:
    """`n` parameter sets drawn log-normally about `params` (masses and damping stay positive):
    from the fit's covariance of the parameters' logs where it is given (`fit -o` writes it;
    poorly identified parameters that trade off keep the limit cycle, as the log did), as a
    multivariate t with the covariance's degrees of freedom where it states them (a
    standard error from 17 segments is itself known to about ±17 %; the V_f interval's
    under-coverage over random vehicles came from elsewhere, VF_MODEL_SD), else
    each parameter independently with its standard error, which ignores the trade-offs and
    gives intervals that are too wide. Parameters with neither are held."""
    rng = np.random.default_rng(seed)
    base = params.to_dict()
    drawn = drawable(params, stderr, log_cov)
    if drawn is not None:
        names, C = drawn
        w, V = np.linalg.eigh((C + C.T) / 2)
        L = V * np.sqrt(np.clip(w, 0, None))  # C = L L', positive semidefinite part
        dof = _dof(log_cov.get("dof"))
        out = []
        for _ in range(n):
            z = L @ rng.normal(size=len(names))
            if dof is not None:  # a multivariate t: the covariance itself estimated from dof + 1 pieces
                z = z / math.sqrt(rng.chisquare(dof) / dof)
            out.append(dataclasses.replace(params, **{k: base[k] * math.exp(z[i]) for i, k in enumerate(names)}))
        return out
    names = [k for k, se in stderr.items() if k in base and se is not None and math.isfinite(se) and se > 0
             and base[k] != 0]
    out = []
    for _ in range(n):
        upd = {k: base[k] * math.exp(rng.normal(0.0, stderr[k] / abs(base[k]))) for k in names}
        out.append(dataclasses.replace(params, **upd))
    return out


def _given_held(C: np.ndarray, keep: list[int], held: list[int]) -> np.ndarray:
    """The covariance of the `keep` parameters' logs with the `held` ones fixed at their
    values: the conditional C_kk - C_kh C_hh^+ C_hk, not the marginal C_kk."""
    Ckk = C[np.ix_(keep, keep)]
    if not held:
        return Ckk
    Ckh = C[np.ix_(keep, held)]
    return Ckk - Ckh @ np.linalg.pinv(C[np.ix_(held, held)]) @ Ckh.T


# The fitted model's V_f also carries a systematic error that no parameter draw shows (1 Hz
# GPS between fixes, the controller's timing, the current's own model error): over 17 random
# vehicles fitted from three-pair trials (bench_levels_coverage, vehicles 30000+), whole
# vehicles came out 2-4 % off with intervals of ±1.5-4 %, and the intervals covered 87 % of
# the pairs. Counted as 1 % (1 sd) beside the draws' spread; checked on 20 other vehicles.
VF_MODEL_SD = 0.01
# Δψ's, likewise: over 20 random vehicles (30000+) the intervals of a model conditioned on its
# trial's calibrations (estimators.conditioning) covered 88 % of the pairs inside the tested
# hull, and a second vehicle's fit was called disagreeing with its trial; with 0.5° (1 sd)
# beside the draws and the calibrations, 98 %. Checked on 60 other vehicles (40000+, 50000+,
# 60000+): 100, 95 and 97 %.
DPSI_MODEL_SD_DEG = 0.5


def _with_model_error(nom: float, lo: float, hi: float, sd: float) -> tuple[float, float]:
    """A 95 % interval about `nom` widened by a normal error of `sd` in quadrature, each side."""
    z = 1.959964
    return nom - math.hypot(nom - lo, z * sd), nom + math.hypot(hi - nom, z * sd)


def _dof(v) -> float | None:
    """The covariance's degrees of freedom as the model file gives them, or None (a normal)."""
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) and v >= 1 else None


def _wrap_deg(d):
    return (np.asarray(d) + 180.0) % 360.0 - 180.0


def table(params: VehicleParams, level_pairs, stderr: dict[str, float] | None = None, samples: int = 200,
          seed: int = 0, controller_rate: float | None = 10.0, log_cov: dict | None = None,
          done=None) -> list[dict]:
    """One row per pair: each quantity of QUANTITIES for the model itself, and its 2.5-97.5 %
    interval over `samples` draws (None without an uncertainty)."""
    draws = draw_params(params, stderr or {}, samples, seed, log_cov) if (stderr or log_cov) and samples > 0 else []
    runs = [(params, a0, da) for a0, da in level_pairs] + [(p, a0, da) for a0, da in level_pairs for p in draws]
    cyc = limit_cycles(runs, controller_rate=controller_rate, done=done)
    k, n = len(draws), len(level_pairs)
    return [_row(a0, da, cyc[i], cyc[n + i * k: n + (i + 1) * k]) for i, (a0, da) in enumerate(level_pairs)]


def _row(a0, da, nominal, mine) -> dict:
    row = {"a0": a0, "da": da, "delta_psi_deg": math.degrees(nominal.delta_psi), "v_f": nominal.v_f,
           "period_s": float(nominal.period), "turn_radius_m": float(nominal.turn_radius),
           "excursion_m": float(nominal.excursion), "d_max_m": float(nominal.d_max),
           "settled": bool(math.isfinite(nominal.v_f))}
    if not row["settled"]:
        row["note"] = "no limit cycle: the vehicle does not turn at both levels, or did not settle"
    for q in QUANTITIES:
        row[q + "_ci"] = None
    if not mine:
        return row
    vals = {"delta_psi_deg": np.degrees([c.delta_psi for c in mine]), "v_f": [c.v_f for c in mine],
            "period_s": [c.period for c in mine], "turn_radius_m": [c.turn_radius for c in mine],
            "excursion_m": [c.excursion for c in mine]}
    good = np.isfinite(vals["v_f"])
    if good.sum() >= max(10, 0.5 * len(mine)):
        for q, v in vals.items():
            v = np.asarray(v, float)[good]
            if q == "delta_psi_deg" and row["settled"]:  # about the nominal, so a wrap cannot split it
                v = row[q] + _wrap_deg(v - row[q])
            row[q + "_ci"] = _interval(q, v, row[q])
    if good.sum() < len(mine):
        row["note"] = f"{len(mine) - int(good.sum())} of {len(mine)} draws found no limit cycle"
    _mark_determined(row)
    return row


def _interval(q: str, v: np.ndarray, nom: float) -> list[float]:
    """The 95 % interval of quantity `q` from its draws `v` about the model's own value
    `nom`, with the model's own error beside."""
    lo, hi = np.percentile(v, [2.5, 97.5])
    if math.isfinite(nom) and not (lo < nom < hi) or (math.isfinite(nom) and min(nom - lo, hi - nom) < 0.2 * (hi - lo)):
        # the draws fall to one side of the model's own value (a bound, a skewed likelihood):
        # the interval is widened to the mirror image, so it never ends at the value it is an
        # interval of
        lo, hi = min(lo, 2 * nom - hi), max(hi, 2 * nom - lo)
    if q == "v_f" and math.isfinite(nom):
        lo, hi = _with_model_error(nom, lo, hi, VF_MODEL_SD * abs(nom))
    if q == "delta_psi_deg" and math.isfinite(nom):
        lo, hi = _with_model_error(nom, lo, hi, DPSI_MODEL_SD_DEG)
    return [float(lo), float(hi)]


def mark_unconverged(rows: list[dict]) -> None:
    """Every pair of a model whose fit stopped before a minimum is UNDETERMINED: its intervals
    are the curvature of a slope, not an uncertainty (a fit still creeping along a valley gave
    Δψ 16-23° and V_f 29 % off with intervals that excluded the truth, at pairs the trial
    had tested)."""
    for row in rows:
        if row.get("settled"):
            row["determined"] = False
            row["note"] = ("the fit of this model did not converge (its optimiser was still creeping along a "
                           "valley when it stopped): no interval bounds its error; fit it again from a longer log")


FITTED_BESIDE = 3  # the current (N, E) and the command delay, fitted with the parameters


def too_few_segments(log_cov: dict | None) -> tuple[int, int] | None:
    """(segments, unknowns) when the fit's cluster-robust covariance came from fewer segments
    than it had unknowns, else None. Its rank is at most the segments less one: the sample
    trial's 10-minute fit had 4 segments for 13 unknowns, so its draws varied 3 directions and
    held the rest, and its Δψ at the pair the trial ran came out -68.2° (±1.0°) where the
    vehicle's is -64.4°."""
    dof = _dof((log_cov or {}).get("dof"))
    names = (log_cov or {}).get("names") or []
    unknowns = len(names) + FITTED_BESIDE
    if dof is None or not names or dof + 1 > unknowns:
        return None
    return int(dof) + 1, unknowns


def mark_too_few_segments(rows: list[dict], segments: int, unknowns: int) -> None:
    """Every pair of a model whose covariance cannot bound its uncertainty is UNDETERMINED."""
    for row in rows:
        if row.get("settled"):
            row["determined"] = False
            row["note"] = (f"the fit had {segments} segments of its log for {unknowns} unknowns, so its covariance "
                           f"bounds at most {segments - 1} directions of the model's uncertainty and no interval "
                           f"here bounds the error; fit a longer log: at least {unknowns + 1} segments "
                           f"({(unknowns + 1) * 2} min at fit's default --segment of 120 s)")


def mark_disagreeing(rows: list[dict], note: str) -> None:
    """Every pair of a model that disagrees with its own trial's calibrations is UNDETERMINED."""
    for row in rows:
        if row.get("settled"):
            row["determined"] = False
            row["note"] = note


def _mark_determined(row: dict) -> None:
    """`determined`: whether the model's uncertainty leaves a value to act on at this pair. A
    Δψ interval wider than ±30°, or a V_f interval that reaches 0, does not (a fit that could
    not identify its damping gave Δψ ±170° and V_f -6 … 7 cm/s): such a row says so and is
    never recommended."""
    dci, vci = row.get("delta_psi_deg_ci"), row.get("v_f_ci")
    if not row["settled"] or dci is None or vci is None:
        return
    half = (dci[1] - dci[0]) / 2
    row["determined"] = bool(half <= MAX_DPSI_HALF_WIDTH_DEG and vci[0] > 0)
    if not row["determined"]:
        row["note"] = (f"the model's uncertainty does not determine this pair (Δψ ±{half:.0f}°, V_f from "
                       f"{100 * vci[0]:.1f} cm/s): fit a trial that ran near it, or a longer one")


HULL_TOLERANCE = 2.5  # command points: a pair this close to the tested ones counts as tested


def inside_tested(tested: list[tuple[float, float]], a0: float, da: float) -> bool:
    """Whether (a0, Δa) lies in the convex hull of the tested pairs (give or take
    HULL_TOLERANCE points of command): one tested pair is a point, two a segment."""
    pts = np.asarray(tested, float).reshape(-1, 2)
    q = np.array([a0, da], float)
    if pts.shape[0] == 0:
        return False
    if pts.shape[0] >= 3 and np.linalg.matrix_rank(pts - pts[0]) == 2:
        from scipy.spatial import Delaunay

        if Delaunay(pts).find_simplex(q) >= 0:
            return True
    # the distance to the nearest point or segment between tested pairs
    best = float(np.min(np.hypot(*(pts - q).T)))
    for i in range(len(pts)):
        for j in range(i + 1, len(pts)):
            a, b = pts[i], pts[j]
            ab = b - a
            u = float(np.clip(np.dot(q - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
            best = min(best, float(np.hypot(*(a + u * ab - q))))
    return best <= HULL_TOLERANCE


def mark_extrapolated(rows: list[dict], tested: list[tuple[float, float]] | None) -> None:
    """Each row's `extrapolated`: outside the tested pairs' hull (None when nothing is known of
    what was tested)."""
    for r in rows:
        r["extrapolated"] = None if not tested else not inside_tested(tested, r["a0"], r["da"])


def recommend(rows: list[dict], current: float, margin: float = 0.2, allow_extrapolated: bool = False) -> dict:
    """Against a current of `current` m/s the vehicle makes headway only where V_f exceeds it:
    a pair qualifies when its V_f (the interval's low end where there is one) is at least
    (1 + margin) times the current. Returns the pair with the best margin and the smallest a0
    that qualifies (the gentlest on the one thruster), and marks every row."""
    best = gentle = None
    for r in rows:
        vf = r["v_f_ci"][0] if r.get("v_f_ci") else r["v_f"]
        r["margin"] = (vf / current - 1.0) if current > 0 and math.isfinite(vf) else (math.inf if current == 0 else None)
        r["qualifies"] = bool(r["settled"] and r["margin"] is not None and r["margin"] >= margin)
        if r["qualifies"] and r.get("extrapolated") and not allow_extrapolated:
            continue  # qualifies by the model, but no trial ran near it: not recommended unless asked
        if r.get("determined") is False:
            continue  # the model's uncertainty leaves no value to act on there
        if r["qualifies"]:
            if best is None or r["margin"] > best["margin"]:
                best = r
            if gentle is None or (r["a0"], -r["margin"]) < (gentle["a0"], -gentle["margin"]):
                gentle = r
    return {"current": current, "margin": margin, "best": best and {"a0": best["a0"], "da": best["da"]},
            "smallest_a0": gentle and {"a0": gentle["a0"], "da": gentle["da"]},
            "within_tested": not allow_extrapolated and any(r.get("extrapolated") is not None for r in rows)}


def consistency(model_rows: list[dict], calibrations: list[dict]) -> list[dict]:
    """The model's Δψ at each calibrated phase's levels against the phase's calibrated Δψ: a
    disagreement beyond the combined 95 % uncertainty (the model's interval and the
    calibration's, each taken as normal) means the model or the calibration is not to be
    trusted there."""
    out = []
    for cal, row in zip(calibrations, model_rows):
        if cal.get("delta_psi_deg") is None or not row["settled"]:
            out.append({"a0": row["a0"], "da": row["da"], "calibrated_deg": cal.get("delta_psi_deg"),
                        "model_deg": row["delta_psi_deg"], "difference_deg": None, "limit_deg": None,
                        "agrees": None})
            continue
        diff = float(_wrap_deg(row["delta_psi_deg"] - cal["delta_psi_deg"]))
        half_cal = (cal["delta_psi_ci_deg"][1] - cal["delta_psi_ci_deg"][0]) / 2
        half_model = (row["delta_psi_deg_ci"][1] - row["delta_psi_deg_ci"][0]) / 2 if row.get("delta_psi_deg_ci") else 0.0
        limit = math.hypot(half_cal, half_model)
        # V_f too: a model whose drift speed is off is as untrustworthy as one whose angle is
        vf_diff = vf_limit = None
        if cal.get("v_f") is not None and cal.get("v_f_ci") is not None and math.isfinite(row["v_f"]):
            vf_diff = float(row["v_f"] - cal["v_f"])
            half_m = (row["v_f_ci"][1] - row["v_f_ci"][0]) / 2 if row.get("v_f_ci") else 0.0
            vf_limit = math.hypot((cal["v_f_ci"][1] - cal["v_f_ci"][0]) / 2, half_m)
        agrees = abs(diff) <= limit and (vf_diff is None or abs(vf_diff) <= vf_limit)
        out.append({"a0": row["a0"], "da": row["da"], "calibrated_deg": cal["delta_psi_deg"],
                    "model_deg": row["delta_psi_deg"], "difference_deg": diff, "limit_deg": limit,
                    "calibrated_v_f": cal.get("v_f"), "model_v_f": row["v_f"], "v_f_difference": vf_diff,
                    "v_f_limit": vf_limit, "agrees": agrees})
    return out


def flat_rows(rows: list[dict], with_recommendation: bool) -> list[dict]:
    """The table as flat records (one value per field, intervals as _lo/_hi), for the onboard
    software's CSV."""
    flat = []
    for r in rows:
        f = {"a0": r["a0"], "da": r["da"]}
        for q in QUANTITIES:
            f[q] = r[q]
            ci = r.get(q + "_ci")
            f[q + "_lo"], f[q + "_hi"] = (ci if ci else (None, None))
        f["d_max_m"], f["settled"], f["extrapolated"] = r["d_max_m"], r["settled"], r.get("extrapolated")
        f["determined"] = r.get("determined")
        if with_recommendation:
            f["qualifies"], f["margin"] = r["qualifies"], r["margin"]
        flat.append(f)
    return flat
