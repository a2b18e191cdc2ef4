"""`auv-replay levels`: the onboard table of Δψ, V_f, period, turning radius and excursion for
each (a0, Δa), with 95 % intervals, a recommendation against a current, and a check against a
calibration trial."""
from __future__ import annotations

import math
from pathlib import Path

import click

from ..errors import BadInputError
from ..io_util import check_output
from .common import check_inputs, controller_rate as parse_rate, counting, emit_json, estimate, rate_text
from .help import Num, command, option
from .options import (CONTROLLER, MODEL, OUTPUT, PLOT_FORMATS, controller_rate_option, deprecated, aliased,
                      json_option, model_choice, model_options, param_sd_option, plot_option, seed_option, stack,
                      verbosity)

LEVELS = "Levels and recommendation"
EXAMPLES = (
    ("The table for a fitted model, and the pair to use against a 5 cm/s current:",
     "auv-replay levels --model model.json --current-speed 0.05"),
    ("Table 2's MEDUSA at three pairs, checked against a calibration trial, as CSV for the vehicle:",
     "auv-replay levels --vehicle medusa --a0 45,66,80 --da 15,33 --log trial.mcap -o table.csv"),
)


# About two and a half minutes of this 2-core machine (measured: 700-730 limit cycles a
# second, 16,842 in 24 s and 56,000 in 77 s), and about 500 MiB.
MAX_CYCLES = 100_000
CYCLE_BYTES = 1100  # the runs, their draws and results, per limit cycle (measured: 1.1 KB above ~400 MiB)


def _options(f):
    return stack(
        model_options(), param_sd_option,
        option("--samples", type=Num(0, 10000, integer=True), default=200, show_default=True, section=MODEL,
               help="Parameter draws per pair for the 95 % intervals (0: none)."),
        option("--a0", "a0_spec", default="30:90:5", show_default=True, metavar="START:STOP:STEP|LIST",
               section=CONTROLLER, help="Mean port commands [%]."),
        option("--da", "da_spec", default="10:40:5", show_default=True, metavar="START:STOP:STEP|LIST",
               section=CONTROLLER, help="Switching amplitudes [%]."),
        controller_rate_option,
        option("--current-speed", "current_speed", type=Num(0, 5, unit="m/s"), default=None, metavar="SPEED",
               section=LEVELS, help="Current speed [m/s] to make headway against: marks the pairs whose V_f beats "
                                    "it with --margin."),
        deprecated("--current", "--current-speed", "current_speed", type=Num(0, 5, unit="m/s")),
        option("--margin", type=Num(0, 10, unit="fraction"), default=0.2, show_default=True, section=LEVELS,
               help="Required V_f over the current [fraction] (0.2: V_f at least 1.2 x the current)."),
        option("--extrapolate", is_flag=True, section=LEVELS,
               help="Let the recommendation leave the (a0, Δa) pairs a trial tested (the model's extrapolation)."),
        option("--max-cycles", "max_cycles", type=Num(1, 1e9, integer=True), default=MAX_CYCLES, show_default=True,
               section=LEVELS, help="Most limit cycles to simulate (pairs x (draws + 1)); a larger table is refused "
                                    "before any work, with its size [count]."),
        option("--log", "log_path", default=None, type=click.Path(), metavar="TRIAL", section=LEVELS,
               help="A calibration trial: the model's Δψ at each of its phases' levels against the calibrated one."),
        seed_option("the parameter draws"),
        option("-o", "--output", default=None, type=click.Path(dir_okay=False), metavar="FILE.csv", section=OUTPUT,
               help="Write the table as CSV (for the onboard software)."),
        plot_option("heat maps of Δψ and V_f over (a0, Δa)"),
        json_option, verbosity,
    )(f)


def level_range(text: str, option: str) -> list[float]:
    """'30:90:5' (start:stop:step, inclusive) or '45,60,75', in % of full thrust."""
    try:
        if ":" in text:
            a, b, c = (float(x) for x in text.split(":"))
            if not (c > 0 and b >= a and (b - a) / c <= 1000):
                raise ValueError
            vals = [a + k * c for k in range(int(math.floor((b - a) / c + 1e-9)) + 1)]
        else:
            vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise BadInputError(f"{option} {text!r}: expected START:STOP:STEP (like 30:90:5) or a list like 45,60 in %") \
            from None
    if not vals or not all(math.isfinite(v) and 0 <= v <= 100 for v in vals):
        raise BadInputError(f"{option} {text!r}: levels are commands in %, from 0 to 100")
    return [round(v, 6) for v in vals]


def calibrated_phases(log_path: str) -> list[dict]:
    """The trial's phases (a0, Δa and their calibration), for the consistency check."""
    from estimators.calibrate import calibrate as run_calibration
    from estimators.phases import phase_json, trial_in_window

    from ..logs import open_log

    res = open_log([log_path], digests=False)
    trial = estimate(trial_in_window, res.table)
    if trial is not None:
        out = [phase_json(r) for r in trial.phases]
    else:
        c = estimate(run_calibration, res.table)
        out = [{**c.to_json(), "a0": c.a0, "da": c.da}]
    return [c for c in out if c.get("a0") is not None and c.get("da") is not None]


def write_csv(output, rows, rec) -> None:
    import pandas as pd
    from estimators import levels as lv

    from ..io_util import atomic_path

    with atomic_path(output) as tmp:
        pd.DataFrame(lv.flat_rows(rows, rec is not None)).to_csv(tmp, index=False, float_format="%.6g")


def write_plot(plot, t) -> None:
    from ..io_util import atomic_path
    from ..figures import levels_figure

    fig = levels_figure(t["rows"], t["rec"], t["tested"], t["checks"])
    with atomic_path(plot) as tmp:
        fig.savefig(tmp, format=Path(plot).suffix[1:], metadata={"Date": None} if plot.endswith(".svg") else None)


def _ci(r, q, k=1.0, d=1) -> str:
    return f" ({k * r[q + '_ci'][0]:.{d}f} … {k * r[q + '_ci'][1]:.{d}f})" if r.get(q + "_ci") else ""


def row_line(r, rec) -> str:
    if not r["settled"]:
        return f"{r['a0']:>5g} {r['da']:>4g}  {r.get('note', 'no limit cycle')}"
    mark = ("  ok" if r["qualifies"] else "  too slow") if rec is not None else ""
    if r.get("extrapolated"):
        mark += "  (extrapolated: no trial near it)"
    if r.get("determined") is False:
        mark += f"  UNDETERMINED: {r['note']}"
    return (f"{r['a0']:>5g} {r['da']:>4g}  {r['delta_psi_deg']:>7.2f}{_ci(r, 'delta_psi_deg'):<15}  "
            f"{100 * r['v_f']:>5.2f}{_ci(r, 'v_f', 100, 2):<15}  {r['period_s']:>6.1f}  {r['turn_radius_m']:>5.1f}m  "
            f"{r['excursion_m']:>8.1f}m{mark}")


def recommendation_line(rec) -> str:
    b, g = rec["best"], rec["smallest_a0"]
    if b is None:
        return (f"against {100 * rec['current']:.1f} cm/s no pair has V_f {100 * (1 + rec['margin']):.0f} % of it: "
                "the vehicle cannot be trusted to make headway")
    return (f"against {100 * rec['current']:.1f} cm/s (V_f at least {1 + rec['margin']:.2f} x): best margin at "
            f"a0 = {b['a0']:g}, Δa = {b['da']:g}; smallest a0 that qualifies: a0 = {g['a0']:g}, Δa = {g['da']:g}"
            + (" (among the tested pairs; --extrapolate looks beyond them)" if rec.get("within_tested") else ""))


def check_line(c) -> str:
    if c["agrees"] is None:
        return f"check a0 = {c['a0']:g}, Δa = {c['da']:g}: not comparable (no calibration or no model cycle)"
    vf = (f"; V_f {100 * c['model_v_f']:.2f} against {100 * c['calibrated_v_f']:.2f} cm/s (difference "
          f"{100 * c['v_f_difference']:+.2f}, allowed ±{100 * c['v_f_limit']:.2f})") \
        if c.get("v_f_difference") is not None else ""
    return (f"check a0 = {c['a0']:g}, Δa = {c['da']:g}: model {c['model_deg']:.2f}° against calibrated "
            f"{c['calibrated_deg']:.2f}° (difference {c['difference_deg']:+.2f}°, allowed ±{c['limit_deg']:.2f}°)"
            + vf + ("" if c["agrees"] else "  DISAGREE: the model or the calibration is not to be trusted here"))


def _source(t) -> str:
    if not t["log_cov"]:
        return "independent standard errors"
    c = t["conditioning"]
    return "the fit’s covariance" + (", given its trial’s calibrations" if c and c["applied"] else "")


def table_lines(t) -> list[str]:
    head = (f"95 % intervals from {t['samples']} parameter draws "
            f"({_source(t)})" if t["samples"] else
            "no intervals (the model has no standard errors: give --param-sd)")
    lines = [f"model {t['spec']}; {len(t['rows'])} pairs, controller {rate_text(t['rate'])}; " + head,
             f"{'a0':>5} {'Δa':>4}  {'Δψ [°]':>22}  {'V_f [cm/s]':>20}  {'T [s]':>6}  {'radius':>6}  {'excursion':>9}"]
    lines += [row_line(r, t["rec"]) for r in t["rows"]]
    if t["skipped"]:
        lines.append(f"{len(t['skipped'])} pair(s) skipped: " + "; ".join(sorted({w for _, _, w in t["skipped"]})))
    if t["tested"]:
        lines.append("tested pairs (a trial ran there): " + ", ".join(f"{a:g}/{d:g}" for a, d in t["tested"])
                     + f"; {sum(bool(r.get('extrapolated')) for r in t['rows'])} of {len(t['rows'])} pairs lie "
                       "outside them")
    else:
        lines.append("no tested pairs known (give --log TRIAL, or a model from `fit -o`): every value is the model's "
                     "extrapolation")
    cl = conditioning_line(t["conditioning"])
    if cl:
        lines.append(cl)
    if t["rec"] is not None:
        lines.append(recommendation_line(t["rec"]))
    if t["checks"] and t["checks_against"] == "the model's own trial":
        lines.append("the model against its own trial's calibrations (fit -o stored them):")
    return lines + [check_line(c) for c in t["checks"]]


def check_budget(n_pairs: int, samples: int, max_cycles: int) -> None:
    """A table whose limit cycles exceed the budget is refused before any work, with its size."""
    total = n_pairs * (samples + 1)
    if total > max_cycles:
        raise BadInputError(
            f"--a0 x --da give {n_pairs:,} pairs, and with --samples {samples} that is {total:,} limit cycles (about "
            f"{total / 700 / 60:,.0f} min at ~700 a second here, {400 + total * CYCLE_BYTES / 2**20:,.0f} MiB); the budget is "
            f"{max_cycles:,}: coarsen the grid, lower --samples, or raise --max-cycles")


def compute(spec, opt, a0_spec, da_spec, controller_rate, samples, param_sd, seed, current_speed, margin, log_path,
            extrapolate, max_cycles: int = MAX_CYCLES) -> dict:
    """The table and what goes with it: the pairs, their intervals, the tested pairs, the
    recommendation and the checks against the trial."""
    from estimators import levels as lv

    from estimators.conditioning import condition

    from ..model_file import fit_unconverged, load_model, model_uncertainty, tested_calibrations, tested_levels

    params, _ = load_model(spec, opt)
    rate = parse_rate(controller_rate)
    grid, skipped = lv.pairs(level_range(a0_spec, "--a0"), level_range(da_spec, "--da"))
    if not grid:
        raise BadInputError(f"--a0 {a0_spec} --da {da_spec}: no feasible pair (Δa ≤ a0, a0 + Δa ≤ 100)")
    stderr, log_cov = model_uncertainty(spec, "--model")
    if param_sd is not None:
        stderr, log_cov = {k: abs(v) * param_sd for k, v in params.to_dict().items()}, None
    n = int(samples) if (stderr or log_cov) else 0
    check_budget(len(grid), n, int(max_cycles))
    cond = None
    tested_cal = tested_calibrations(spec) if param_sd is None else None
    short = lv.too_few_segments(log_cov) if param_sd is None else None
    unconverged = param_sd is None and fit_unconverged(spec)
    if tested_cal and log_cov and n and not unconverged and short is None:
        cond = estimate(condition, params, stderr, log_cov, tested_cal, rate)
        if cond is not None and cond.note is None:
            params, log_cov = cond.params, cond.log_cov
    # the model against its own trial's calibrations where it was not conditioned on them (no
    # measured current, too few segments, a disagreement): the sample trial's fit, from 4
    # segments, disagreed with its trial by 3.9° at the one pair it ran, with an interval of ±1°
    applied = cond is not None and cond.note is None
    own = tested_cal["phases"] if tested_cal and not log_path and not applied else []
    cal_phases = calibrated_phases(log_path) if log_path else [c for c in own if c.get("a0") is not None]
    extra = [(float(c["a0"]), float(c["da"])) for c in cal_phases]
    check_budget(len(grid) + len(extra), n, int(max_cycles))
    rows_all = estimate(lv.table, params, grid + extra, stderr, n, int(seed), rate, log_cov,
                        done=counting("levels: ", "limit cycles"))
    rows, check_rows = rows_all[:len(grid)], rows_all[len(grid):]
    if unconverged:
        lv.mark_unconverged(rows)
    elif short is not None:
        lv.mark_too_few_segments(rows, *short)
    elif cond is not None and cond.disagrees:
        lv.mark_disagreeing(rows, cond.note)
    tested = list(dict.fromkeys(tested_levels(spec) + extra))
    lv.mark_extrapolated(rows, tested)
    rec = lv.recommend(rows, float(current_speed), float(margin), allow_extrapolated=extrapolate) \
        if current_speed is not None else None
    return {"spec": spec, "rate": rate, "samples": n, "stderr": stderr, "log_cov": log_cov, "rows": rows,
            "skipped": skipped, "tested": tested, "rec": rec, "conditioning": _conditioning_json(cond),
            "checks": lv.consistency(check_rows, cal_phases) if cal_phases else [],
            "checks_against": "the trial given with --log" if log_path else "the model's own trial" if cal_phases else None}


def _conditioning_json(c) -> dict | None:
    if c is None:
        return None
    return {"applied": c.note is None, "pairs": [list(p) for p in c.pairs], "note": c.note, "at_pairs": c.before}


def conditioning_line(c) -> str | None:
    """What the trial's calibrations did to the model: where they moved it, or why not."""
    if c is None:
        return None
    if not c["applied"]:
        return f"note: {c['note']}"
    moved = "; ".join(f"{r['a0']:g}/{r['da']:g}: Δψ {r['model_deg']:.2f} → {r['conditioned_deg']:.2f}° (calibrated "
                      f"{r['calibrated_deg']:.2f}°)" for r in c["at_pairs"])
    return "conditioned on its trial's calibrations at the tested pairs: " + moved


def to_json(t) -> dict:
    return {"model": t["spec"], "controller_rate_hz": t["rate"], "samples": t["samples"],
            "uncertainty": ("the fit's covariance of the parameters" if t["log_cov"] else
                            "parameter standard errors, drawn independently" if t["stderr"] else None),
            "rows": t["rows"], "skipped": [{"a0": a, "da": d, "reason": w} for a, d, w in t["skipped"]],
            "tested_levels": [list(p) for p in t["tested"]], "recommendation": t["rec"],
            "conditioning": t["conditioning"], "consistency": t["checks"], "checks_against": t["checks_against"]}


def register(group):
    @command(group, examples=EXAMPLES)
    @_options
    def levels(model_file, vehicle_name, param_sd, samples, a0_spec, da_spec, controller_rate, current_speed, margin,
               extrapolate, max_cycles, log_path, seed, output, plot, as_json):
        """The onboard table: Δψ, V_f, period, turning radius and excursion for each (a0, Δa), with 95 % intervals."""
        spec, opt = model_choice(model_file, vehicle_name, "levels")
        if output:
            check_output(output, (".csv",), "-o")
        if plot:
            check_output(plot, PLOT_FORMATS, "--plot")
        if log_path:
            check_inputs([log_path])
        t = compute(spec, opt, a0_spec, da_spec, controller_rate, samples, param_sd, seed,
                    aliased(current_speed, "current_speed"), margin, log_path, extrapolate, max_cycles)
        if output:
            write_csv(output, t["rows"], t["rec"])
        if plot:
            write_plot(plot, t)
        if as_json:
            emit_json(to_json(t))
            return
        lines = table_lines(t) + [f"wrote {p}" for p in (output, plot) if p]
        click.echo("\n".join(lines))

    return levels
