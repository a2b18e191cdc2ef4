"""`auv-replay calibrate`: the Δψ to load onboard, from a trial's spiral (or from each of its
level pairs)."""
from __future__ import annotations

import math
import time

import click

from ..errors import BadInputError, InsufficientDataError
from ..io_util import check_output
from .common import check_inputs, emit_json, estimate
from .help import Num, command, option
from .options import (REPORT_FORMATS, json_option, log_argument, log_options, open_log_from, report_option,
                      stack, verbosity)

WINDOW = "Window and axis"
EXAMPLES = (
    ("The Δψ to load onboard after a law (11) trial whose switching axis was North:",
     "auv-replay calibrate trial.mcap --axis 0"),
    ("The third level pair of a multi-phase trial, with an HTML report:",
     "auv-replay calibrate trial.bag --phase 3 --report trial.html"),
)
PARTIAL_KEYS = ("delta_psi_deg", "delta_psi_ci_deg", "v_f", "v_f_ci", "v_xf", "v_yf", "period_s", "cycles",
                "transient_end_s", "a0", "da", "switch_axis_deg", "unmeasured_current_deg_per_cm_s", "positions")


def _options(f):
    return stack(
        log_argument, log_options,
        option("--from", "t_from", type=Num(-1e9, 1e9, unit="s"), default=None, section=WINDOW,
               help="Start of the window [s from log start]."),
        option("--to", "t_to", type=Num(-1e9, 1e9, unit="s"), default=None, section=WINDOW,
               help="End of the window [s from log start]."),
        option("--axis", "axis_deg", type=Num(-360, 360, unit="deg"), default=None, section=WINDOW,
               help="The switching axis σ [deg] if known (0 for law 11); inferred from the switches otherwise."),
        option("--phase", "phase_k", type=Num(1, 1000, integer=True), default=None, metavar="K", section=WINDOW,
               help="In a trial of several level pairs, the K-th spiral phase (as listed) is the one reported."),
        report_option("the spiral, its centroids and drift line, Δψ, V_f, T, the axis, the transient"),
        json_option, verbosity,
    )(f)


def choose(trial, phase_k):
    """(index, calibration) of the phase reported: the one asked for, or the one with most periods."""
    if phase_k is not None and phase_k > len(trial.phases):
        n = len(trial.phases)
        raise BadInputError(f"--phase {phase_k}: the log has {n} spiral phase{'s' if n != 1 else ''}; give 1 to {n}")
    k = phase_k - 1 if phase_k is not None else max(
        range(len(trial.phases)), key=lambda i: (trial.phases[i].calibration.cycles
                                                 if trial.phases[i].calibration else -1))
    chosen = trial.phases[k]
    if chosen.calibration is None:
        raise InsufficientDataError(f"phase {k + 1} ({chosen.phase.start:.1f} … {chosen.phase.end:.1f} s): "
                                    f"{chosen.reason}")
    return k, chosen.calibration


def _refused(exc, log_paths, as_json) -> None:
    """A refusal says where to go instead; with --json, what is known is printed first."""
    if getattr(exc, "homing", False):
        exc.args = (f"{exc}; nothing to load onboard from this log: `auv-replay replay {' '.join(log_paths)}` "
                    "replays a homing run",)
    partial = getattr(exc, "partial", {})
    if as_json and partial:
        emit_json({**{k: None for k in PARTIAL_KEYS}, "current": partial.get("current"), "warnings": [str(exc)]})


def calibration_json(cal, trial, k, report) -> dict:
    from estimators.phases import phase_json

    out = cal.to_json()
    if trial is not None:
        out.update(phase=k + 1, phases=[phase_json(r) for r in trial.phases], current_source=trial.current_source)
    else:
        out["phases"] = [{"start_s": cal.window[0], "end_s": cal.window[1], "a0": cal.a0, "da": cal.da,
                          **cal.to_json(), "reason": None}]
    if report is not None:
        out["report"] = str(report)
    return out


def calibration_lines(cal) -> list[str]:
    j = cal.to_json()
    load = ("← load this onboard" if cal.current is not None else
            f"← load this onboard if the trial had no current (each cm/s unmeasured moves it by up to "
            f"±{j['unmeasured_current_deg_per_cm_s']:.1f}°)")
    delay = f", switch delay {cal.switch_delay:.2f} s" if math.isfinite(cal.switch_delay) else " (given)"
    lines = [
        f"Δψ = {j['delta_psi_deg']:.2f}°  (95 % CI {j['delta_psi_ci_deg'][0]:.2f} … {j['delta_psi_ci_deg'][1]:.2f}°)   "
        + load,
        f"V_f = {100 * cal.v_f:.2f} cm/s  (95 % CI {100 * cal.v_f_ci[0]:.2f} … {100 * cal.v_f_ci[1]:.2f})   "
        f"V_xf = {100 * cal.v_xf:.2f}, V_yf = {100 * cal.v_yf:.2f} cm/s (axis frame)",
        f"period T = {cal.period:.2f} s over {cal.cycles} whole periods; transient ended at {cal.transient_end:.1f} s",
        f"commands a0 = {cal.a0 if cal.a0 is not None else '?'}, Δa = {cal.da if cal.da is not None else '?'}; "
        f"switching axis σ = {math.degrees(cal.axis):.2f}° ± {math.degrees(cal.axis_se):.2f}°" + delay,
        f"window {cal.window[0]:.1f} … {cal.window[1]:.1f} s; switches from the {cal.switch_source}",
        cal.positions_line(),
    ]
    if cal.current is not None:
        lines.append(f"current {100 * cal.current.n:.2f} N, {100 * cal.current.e:.2f} E cm/s "
                     f"(from {cal.current.turns} turns)")
    return lines + [f"note: {w}" for w in cal.warnings]


def _phase_line(trial, i: int, chosen: int, p) -> str:
    c = trial.phases[i].calibration
    head = f"{'*' if i == chosen else ' '}{i + 1:>2}  {p.start:7.1f} … {p.end:7.1f} s  a0 = {p.a0:g}, Δa = {p.da:g}"
    if c is None:
        return f"{head}  not calibrated: {trial.phases[i].reason}"
    j = c.to_json()
    lo, hi = j["delta_psi_ci_deg"]
    return (f"{head}  Δψ = {j['delta_psi_deg']:.2f}° ({lo:.2f} … {hi:.2f})  V_f = {100 * c.v_f:.2f} cm/s "
            f"({100 * c.v_f_ci[0]:.2f} … {100 * c.v_f_ci[1]:.2f})  T = {c.period:.2f} s  {c.cycles} periods")


def phase_lines(trial, chosen: int) -> list[str]:
    """One line per phase in time order: each spiral with its Δψ, V_f, T and periods (or why it
    is not calibrated), the constant-command and other stretches; then the current."""
    lines = [f"{len(trial.phases)} spiral phases (Δψ to load onboard for each level pair):"]
    number = {r.phase.start: i for i, r in enumerate(trial.phases)}
    for p in trial.all_phases or [r.phase for r in trial.phases]:
        if p.kind == "spiral":
            lines.append(_phase_line(trial, number[p.start], chosen, p))
            continue
        what = f"constant command a_p = {p.levels[0]:g} (circles: the current)" if p.kind == "constant" \
            else "no single-thruster switching law (idle, manual or transit)"
        lines.append(f"  -  {p.start:7.1f} … {p.end:7.1f} s  {what}")
    cur = trial.current
    if cur is not None:
        (n0, n1), (e0, e1) = cur.ci()
        lines.append(f"current {100 * cur.n:.2f} N, {100 * cur.e:.2f} E cm/s (95 % CI N {100 * n0:.2f} … {100 * n1:.2f}, "
                     f"E {100 * e0:.2f} … {100 * e1:.2f}), {trial.current_source}")
    else:
        lines.append(f"current: {trial.current_source}; V_f and Δψ of every phase include it")
    return lines + ["(* the phase --json gives at its top level; choose another with --phase K; --report has every phase)"]


def register(group):
    @command(group, examples=EXAMPLES)
    @_options
    def calibrate(log_paths, t_from, t_to, axis_deg, phase_k, report, as_json, **log_opts):
        """Δψ and V_f (95 % CI) from a recorded spiral under law (11) or (22): the Δψ to load onboard."""
        run(log_paths, t_from, t_to, axis_deg, phase_k, report, as_json, log_opts)

    return calibrate


def _slow_progress():
    """Progress lines on stderr for a calibration that takes a while (a long log): a stage's
    line is printed once 2 s have gone by, so a short trial's output stays as it is."""
    from .common import progress_printer

    say, t0 = progress_printer(), time.perf_counter()

    def progress(msg: str) -> None:
        if time.perf_counter() - t0 > 2.0:
            say(msg)

    return progress


def run(log_paths, t_from, t_to, axis_deg, phase_k, report, as_json, log_opts) -> None:
    from estimators.calibrate import calibrate as run_calibration
    from estimators.phases import trial_in_window

    check_inputs(log_paths)
    if report is not None:
        check_output(report, REPORT_FORMATS, "--report", inputs=log_paths)
    progress = _slow_progress()
    res = open_log_from(log_paths, **log_opts, digests=report is not None)
    progress(f"read {len(res.table):,} rows; finding the spiral phases and calibrating")
    if t_from is not None and t_to is not None and t_to <= t_from:
        raise BadInputError(f"--from {t_from} / --to {t_to}: the window is empty")
    axis = math.radians(axis_deg) if axis_deg is not None else None
    trial = estimate(trial_in_window, res.table, t_from, t_to, axis)
    if phase_k is not None and trial is None and phase_k > 1:
        raise BadInputError(f"--phase {phase_k}: the log has 1 spiral phase; give 1 to 1")
    k = 0
    try:
        if trial is not None:  # several level pairs: the chosen phase, or the one with the most periods
            k, cal = choose(trial, phase_k)
        else:
            cal = estimate(run_calibration, res.table, t_from, t_to, axis=axis)
    except InsufficientDataError as exc:
        _refused(exc, log_paths, as_json)
        raise
    if report is not None:
        from ..report import write_report_file
        from .common import command_line

        progress(f"calibrated; writing the report {report}")
        write_report_file(report, "calibrate", cal, log_paths, res, command_line(), trial=trial)
    if as_json:
        emit_json(calibration_json(cal, trial, k, report))
        return
    lines = phase_lines(trial, k) if trial is not None else calibration_lines(cal)
    if report is not None:
        lines.append(f"wrote {report}")
    click.echo("\n".join(lines))
