"""`auv-replay replay`: an incident, what the vehicle did against what the model predicts, and
why; a Rerun recording, and a report on request."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import click

from ..errors import BadInputError
from ..io_util import check_output
from .common import check_inputs, controller_rate as parse_rate, emit_json, floats, is_verbose, log, one_of, \
    progress_printer, rate_text
from .help import Num, command, option
from .options import (MODEL, OUTPUT, REPORT_FORMATS, TARGET, VIEWER, controller_rate_option, current_option,
                      json_option, log_argument, log_options, model_choice, model_options, open_log_from,
                      parse_current, report_option, stack, target_options, verbosity)

EXAMPLES = (
    ("The bundled incident, with the model fitted to the log:", "auv-replay replay sample_logs/incident.mcap"),
    ("With a model from an earlier fit, a what-if at the calibrated Δψ, and a report for the ticket:",
     "auv-replay replay incident.mcap --model model.json --what-if dpsi=-64.4 --report incident.pdf"),
    ("On a lab server, for a browser on another machine:",
     "auv-replay replay incident.bag --target 38.6925,-9.2255 --serve --bind 0.0.0.0"),
)


def _options(f):
    return stack(
        log_argument, log_options, target_options,
        option("--radius", type=Num(0, 1e5, open_lo=True, unit="m"), default=10.0, show_default=True, section=TARGET,
               help="Arrival radius about the target [m]."),
        option("--fault-at", type=Num(0, 1e9, unit="s"), default=None, section=TARGET,
               help="Fault time [s from log start] if the log does not show it."),
        model_options("Vehicle model JSON written by `fit -o` [default: fitted to this log]."),
        current_option("The current [m/s] North and East during the homing [default: the model file's, or "
                       "estimated from the log]."),
        controller_rate_option,
        option("--what-if", "what_ifs", multiple=True, metavar="SPEC", section=MODEL,
               help="Another predicted run: dpsi=DEG, current=N,E [m/s] or a0=PCT,da=PCT."),
        option("--rmse-periods", type=Num(1, 1000, integer=True), default=3, show_default=True, section=OUTPUT,
               help="Periods over which the position RMSE is taken."),
        report_option("the summary, the explanations, the map, distance and heading over time, the model and "
                      "the log's provenance (SHA-256, UTC span)"),
        json_option,
        _viewer_options, verbosity,
    )(f)


def _viewer_options(f):
    return stack(
        option("--rrd", default=None, type=click.Path(dir_okay=False), metavar="FILE.rrd", section=VIEWER,
               help="Rerun recording to write [default: LOG.rrd]."),
        option("--spawn", is_flag=True, section=VIEWER,
               help="Open a native Rerun viewer on this machine (listening on 127.0.0.1 only)."),
        option("--connect", default=None, metavar="URL", section=VIEWER,
               help="Stream to a running viewer (rerun+http://HOST:PORT/proxy)."),
        option("--serve", is_flag=True, section=VIEWER,
               help="Serve the recording to web browsers (the bundled `rerun` server: gRPC and a web viewer) "
                    "until Ctrl-C."),
        option("--bind", default="127.0.0.1", show_default=True, metavar="ADDR", section=VIEWER,
               help="Address --serve listens on; 0.0.0.0 (or ::) lets other machines open it."),
        option("--grpc-port", type=Num(1, 65535, integer=True), default=9876, show_default=True, section=VIEWER,
               help="--serve's gRPC port."),
        option("--web-port", type=Num(1, 65535, integer=True), default=9090, show_default=True, section=VIEWER,
               help="--serve's web viewer port."),
    )(f)


@dataclass
class Request:
    """The replay asked for, checked before any work."""
    params: object
    file_current: tuple | None
    source: str
    given_current: tuple | None
    latlon: tuple | None
    ned: tuple | None
    rate: float | None
    specs: list
    rrd_path: Path
    live_url: str | None


def _rrd_path(rrd: str | None, first: Path) -> Path:
    if rrd is not None:
        if not rrd.strip():
            raise BadInputError("--rrd: empty path; give a file name ending in .rrd, or leave --rrd out for LOG.rrd")
        return Path(rrd)
    return first.with_suffix(".rrd") if first.is_file() else first.parent / (first.resolve().name + ".rrd")


def _model(model_file, vehicle_name):
    from ..model_file import load_model
    from .options import aliased

    if not (aliased(model_file, "model_file") or vehicle_name):
        return None, None, "fit"
    spec, opt = model_choice(model_file, vehicle_name, "replay")
    params, current = load_model(spec, opt)
    return params, current, str(spec)


def check_request(o) -> Request:
    """Everything that can be refused before the log is read: the options, the model file, the
    viewer (--spawn starts one now, --connect must find one listening, --serve's ports free)."""
    from ..logs import detect_format
    from ..pipeline import parse_what_if
    from . import viewer

    check_inputs(o["log_paths"])
    one_of(("--target", o["target_ll"]), ("--target-ned", o["target_ned"]))
    one_of(("--spawn", o["spawn"]), ("--connect", o["connect"]), ("--serve", o["serve"]))
    rate = parse_rate(o["controller_rate"])
    specs = [parse_what_if(w) for w in o["what_ifs"]]
    if o["serve"]:
        viewer.check_ports(o["bind"], (int(o["grpc_port"]), int(o["web_port"])))
    params, file_current, source = _model(o["model_file"], o["vehicle_name"])
    given = parse_current(o["current_opt"])
    ned = floats(o["target_ned"], 2, "--target-ned", "N,E in metres") if o["target_ned"] else None
    latlon = _latlon(o["target_ll"]) if o["target_ll"] else None
    detect_format([Path(p) for p in o["log_paths"]])  # a folder of several logs is refused before any work
    rrd_path = _rrd_path(o["rrd"], Path(o["log_paths"][0]))
    check_output(rrd_path, (".rrd",), "--rrd", inputs=o["log_paths"])
    if o["report"] is not None:
        check_output(o["report"], REPORT_FORMATS, "--report", inputs=o["log_paths"])
    live = None
    if o["connect"] is not None:
        viewer.check_url(o["connect"])
        live = o["connect"]
    elif o["spawn"]:
        live = viewer.spawn_viewer()
    return Request(params, file_current, source, given, latlon, ned, rate, specs, rrd_path, live)


def _latlon(text):
    from ..logs.geo import parse_latlon

    try:
        return parse_latlon(text, "--target")
    except ValueError as exc:
        raise BadInputError(str(exc)) from None


def _current(req: Request):
    if req.given_current is not None:
        return req.given_current, "given by --current"
    if req.file_current is not None:
        return req.file_current, f"from {req.source}"
    return None, None


def write_recording(res, rrd_path: Path, name: str, rec_id: str) -> None:
    """The .rrd, complete under its name or absent."""
    from ..io_util import atomic_path
    from ..render import close_recording, open_recording, render, verify_rrd

    with atomic_path(rrd_path) as tmp:
        try:
            rec = open_recording("auv-replay", str(tmp), False, None, res, name=name, recording_id=rec_id)
            render(res, rec)
            close_recording(rec)  # the footer is written here: the file is whole only now
        except RuntimeError as exc:  # the SDK's file writer failed (a full disk, an I/O error)
            verify_rrd(tmp, rrd_path, f"the SDK's file writer stopped: {exc}")
            raise
        verify_rrd(tmp, rrd_path)


def _fmt(v, unit="s") -> str:
    return "never" if v is None else f"{v:.0f} {unit}"


def summary_lines(res, rate, radius) -> list[str]:
    lg, pr, ol = res.logged.metrics, res.predicted.metrics, res.open_loop.metrics

    def row(name, key, unit="s", width=12, num=None):
        vals = [getattr(m, key) for m in (lg, pr, ol)]
        if num is None:
            return f"{name:<24}" + "".join(f"{_fmt(v, unit):>{width}}" for v in vals)
        return f"{name:<24}" + "".join(f"{v:>10.{num}f} {unit}" for v in vals)

    return [
        f"fault at {res.fault_s:.1f} s ({res.fault_source}); target N {res.target['n']:.1f}, E {res.target['e']:.1f} m",
        f"onboard controller: a0 = {res.controller['a0']:g}, Δa = {res.controller['da']:g}, "
        f"Δψ̂ = {res.controller['dpsi_deg']:.1f}°, {rate_text(rate)}",
        f"model: {res.model_description}; current {100 * res.current[0]:.1f} N {100 * res.current[1]:.1f} E cm/s "
        f"({res.current_source})",
        f"{'':<24}{'logged':>12}{'predicted':>12}{'open loop':>12}",
        row(f"time to {radius:g} m", "time_to_radius_s"),
        row("closest approach", "closest_approach_m", "m", num=1),
        row("final orbit radius", "final_radius_m", "m", num=1),
        row("last switch", "last_switch_s"),
        f"{f'switches to {radius:g} m':<24}" + "".join(f"{'never' if m.switches_to_radius is None else m.switches_to_radius:>12}"
                                                     for m in (lg, pr, ol)),
        row("distance travelled", "distance_m", "m", num=0),
        f"position RMSE over the first {res.rmse_periods} periods: {res.position_rmse_m:.1f} m",
    ]


def result_lines(res, rate, radius, rrd_path, report) -> list[str]:
    from .viewer import rerun_command

    lines = summary_lines(res, rate, radius)
    for run in res.what_if:
        lines.append(f"{run.label}: time to radius {_fmt(run.metrics.time_to_radius_s)}, "
                     f"final radius {run.metrics.final_radius_m:.1f} m")
    lines += [f"why: {e}" for e in res.explanations] + [f"note: {w}" for w in res.warnings]
    lines.append(f"wrote {rrd_path} (open it paused at the fault: {rerun_command('auv-replay')} view {rrd_path}; "
                 f"or with {rerun_command()} {rrd_path})")
    if report is not None:
        lines.append(f"wrote {report}")
    return lines


def register(group):
    @command(group, examples=EXAMPLES)
    @_options
    def replay(**o):
        """Replay an incident: what the vehicle did against what the model predicts, and why."""
        run(o)

    return replay


def run(o: dict) -> None:
    import uuid

    from ..pipeline import replay as run_replay

    progress = progress_printer()
    req = check_request(o)
    log_paths = o["log_paths"]
    progress(f"ingesting {', '.join(log_paths)}")
    res_log = open_log_from(log_paths, **{k: o[k] for k in ("topics", "columns", "heading_units", "time_units",
                                                            "origin", "utm_zone", "max_gap")},
                            digests=o.get("report") is not None)
    df = res_log.table
    if res_log.recovery.damaged:
        log.warning("damaged log: %s", df.attrs.get("recovery"))
    from ..targets import homing_target

    tgt = homing_target(df, req.latlon, req.ned, o["target_ll"], o["target_ned"], log_paths[0])
    cur, cur_source = _current(req)
    res = run_replay(df, target_ned=tgt, fault_at=o["fault_at"], params=req.params, model_source=req.source,
                     radius=o["radius"], what_ifs=req.specs, controller_rate=req.rate,
                     rmse_periods=o["rmse_periods"], progress=progress, current=cur, current_source=cur_source)
    if o["as_json"]:
        for w in res.warnings:
            log.warning("%s", w)
    _outputs(o, req, res, res_log, progress, str(uuid.uuid4()))


def _outputs(o, req, res, res_log, progress, rec_id) -> None:
    from . import viewer

    progress(f"rendering to {req.rrd_path}")
    if not is_verbose():
        # the SDK's own log lines (raw, coloured) would repeat what our one-line errors say
        os.environ.setdefault("RUST_LOG", "off")
    name = Path(o["log_paths"][0]).resolve().name
    write_recording(res, req.rrd_path, name, rec_id)
    if o["report"] is not None:
        from ..report import write_report_file
        from .common import command_line

        progress(f"writing the report {o['report']}")
        write_report_file(o["report"], "replay", res, o["log_paths"], res_log, command_line())
    if req.live_url:  # the same recording to the live viewer, on a stream of its own
        from ..render import close_recording, open_recording, render

        live = open_recording("auv-replay", None, False, req.live_url, res, name=name, recording_id=rec_id)
        render(res, live)
        close_recording(live)
        viewer.open_at_fault(req.live_url)
    progress("done")
    if o["serve"]:
        viewer.serve(req.rrd_path, o["bind"], int(o["grpc_port"]), int(o["web_port"]))
    if o["as_json"]:
        out = res.to_json()
        out["rrd"] = str(req.rrd_path)
        if o["report"] is not None:
            out["report"] = str(o["report"])
        emit_json(out)
        return
    click.echo("\n".join(result_lines(res, req.rate, o["radius"], req.rrd_path, o["report"])))
