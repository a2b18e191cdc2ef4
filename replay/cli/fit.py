"""`auv-replay fit`: the vehicle's model and the current, identified from a log."""
from __future__ import annotations

import math

import click

from ..errors import BadInputError
from ..io_util import check_output
from .common import check_inputs, dumps, emit_json, estimate, progress_printer
from .help import Num, command, option
from .options import OUTPUT, json_option, log_argument, log_options, open_log_from, stack, verbosity

FIT = "Fit"
EXAMPLES = (
    ("The model of a vehicle from an incident log, written for replay and levels:",
     "auv-replay fit incident.mcap -o model.json"),
    ("With the thruster arm known from the drawings:", "auv-replay fit trial.bag --arm 0.25 -o model.json"),
)


def _options(f):
    return stack(
        log_argument, log_options,
        option("--fix", "fix", default="K=0.0036", show_default=True, metavar="NAME=VALUE", section=FIT,
               help="The one known parameter that fixes the scale (K [N/%²], or m [kg], ...)."),
        option("--from", "t_from", type=Num(-1e9, 1e9, unit="s"), default=None, section=FIT,
               help="Start of the window [s from log start]."),
        option("--to", "t_to", type=Num(-1e9, 1e9, unit="s"), default=None, section=FIT,
               help="End of the window [s from log start]."),
        option("--segment", type=Num(10, 1e5, open_lo=True, unit="s"), default=120.0, show_default=True, section=FIT,
               help="Re-simulation segment length [s]."),
        option("--arm", type=Num(0, 10, open_lo=True, unit="m"), default=None, metavar="M", section=FIT,
               help="Hold the thruster arm L at M [m] (the geometry, when known) [default: fitted]."),
        option("-o", "--output", type=click.Path(dir_okay=False), default=None, metavar="FILE.json", section=OUTPUT,
               help="Write the model as JSON (for replay --model, levels and sweep)."),
        json_option, verbosity,
    )(f)


def parse_fix(fix: str) -> dict[str, float]:
    name, sep, value = fix.partition("=")
    try:
        fix_map = {name.strip(): float(value)}
    except ValueError:
        fix_map = {}
    if not sep or not fix_map or not all(math.isfinite(v) and v != 0 for v in fix_map.values()):
        raise BadInputError(f"--fix: expected NAME=VALUE like K=0.0036, got {fix!r}")
    return fix_map


def fit_lines(f) -> list[str]:
    lines = [f"model (scale fixed by {', '.join(f'{k}={v:g}' for k, v in f.scale_fixed_by.items())}; only ratios are "
             "identifiable from motion):"]
    for k, v in f.params.to_dict().items():
        se = f.param_stderr.get(k, 0)
        lines.append(f"  {k:<5} {v:12.5g}  " + (f"± {se:.3g}" if math.isfinite(se) else "(not identified: see the note)"))
    (cn_lo, cn_hi), (ce_lo, ce_hi) = f.current_ci
    lines.append(f"current {100 * f.current[0]:.2f} N [{100 * cn_lo:.2f}, {100 * cn_hi:.2f}], "
                 f"{100 * f.current[1]:.2f} E [{100 * ce_lo:.2f}, {100 * ce_hi:.2f}] cm/s; "
                 f"command delay {f.command_delay:.2f} s")
    if f.limit_cycle:
        lc = f.limit_cycle
        lines.append(f"limit cycle at a0={lc['a0']:g}, Δa={lc['da']:g}: Δψ = {lc['delta_psi_deg']:.2f}°, "
                     f"V_f = {100 * lc['v_f']:.2f} cm/s, T = {lc['period_s']:.2f} s")
    if f.turning_radius:
        lines.append(f"turning radius {f.turning_radius:.2f} m")
    lines.append("NRMSE " + ", ".join(f"{k} {v:.4f}" for k, v in f.nrmse.items()) + f" over {f.segments} segments")
    from estimators.levels import too_few_segments

    short = too_few_segments(f.param_log_cov)
    if short:
        lines.append(f"note: {short[0]} segments for {short[1]} unknowns: the standard errors cover at most "
                     f"{short[0] - 1} directions of the model's uncertainty and understate it; `levels` calls "
                     f"every pair of this model UNDETERMINED (a log of {short[1] + 1} segments or more would do)")
    return lines + [f"note: {w}" for w in f.warnings]


def write_model(out, f, table) -> None:
    """The model, its fit, the level pairs the log ran at (`levels` calls the rest
    extrapolation) and what its spirals measured there (`levels` conditions the model on it)."""
    from estimators.phases import tested_calibrations, tested_level_pairs

    from ..io_util import atomic_path

    tested = [list(p) for p in tested_level_pairs(table)]
    cals = tested_calibrations(table) if tested else None
    with atomic_path(out) as tmp:
        tmp.write_text(dumps({"params": f.params.to_dict(), "fit": f.to_json(), "tested_levels": tested,
                              "tested_calibrations": cals}) + "\n")


def register(group):
    @command(group, examples=EXAMPLES)
    @_options
    def fit(log_paths, fix, t_from, t_to, segment, arm, output, as_json, **log_opts):
        """Fit the vehicle's model and the current to a log (equation error, then output error)."""
        from estimators.fit import fit as run_fit

        check_inputs(log_paths)
        fix_map = parse_fix(fix)
        out = check_output(output, (".json",), inputs=log_paths)[0] if output else None
        progress = progress_printer("fit: ")
        progress(f"ingesting {', '.join(log_paths)}")
        res = open_log_from(log_paths, **log_opts)
        progress(f"fitting the model and the current to {len(res.table):,} rows")
        f = estimate(run_fit, res.table, fix=fix_map, segment_s=segment, t_from=t_from, t_to=t_to, arm=arm,
                     progress=progress)
        progress("done")
        if out is not None:
            from estimators.fit import check_loadable

            estimate(check_loadable, f.params)  # no model file another command would refuse
            write_model(out, f, res.table)
        if as_json:
            emit_json(f.to_json())
            return
        click.echo("\n".join(fit_lines(f) + ([f"wrote {out}"] if out is not None else [])))

    return fit
