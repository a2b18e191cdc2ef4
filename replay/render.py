"""Rendering a ReplayResult to Rerun: the map (logged and predicted paths, target, radius,
switches, fault, current), time series logged against predicted, the phases, two timelines
(UTC log time and seconds since the fault) and a default blueprint.

Columnar logging only (`send_columns`); static styling once. The map shows East to the right
and North up (Rerun's 2-D y axis points down, so points are logged as (E, -N)).
"""
from __future__ import annotations

import math

import numpy as np

SINCE = "since_fault"
UTC = "utc"


def _en(x, y):
    return np.column_stack([np.asarray(y, float), -np.asarray(x, float)])


def _indexes(rr, t_since: np.ndarray, start_utc_ns: int | None):
    idx = [rr.TimeColumn(SINCE, duration=t_since)]
    if start_utc_ns is not None:
        idx.append(rr.TimeColumn(UTC, timestamp=(start_utc_ns + np.round(t_since * 1e9)).astype("datetime64[ns]")))
    return idx


def blueprint(res):
    import rerun.blueprint as rrb

    series = []
    for q in ("u", "v", "r", "a_p", "a_s", "distance"):
        series.append(rrb.TimeSeriesView(origin=f"series/{q}", name=q))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(origin="map", name="map (East right, North up)"),
                         rrb.TextLogView(origin="phases", name="phases"), row_shares=[4, 1]),
            rrb.Vertical(*series, rrb.TimeSeriesView(origin="series/position_error", name="position error")),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=SINCE),
        collapse_panels=False,
    )


def _path(rec, rr, entity, run, start_ns, radius_px=0.15):
    tab = run.table
    ok = np.isfinite(tab.x.to_numpy()) & np.isfinite(tab.y.to_numpy())
    xy = _en(tab.x.to_numpy()[ok], tab.y.to_numpy()[ok])
    rec.log(f"{entity}/path", rr.LineStrips2D([xy], colors=[run.color], radii=[0.05], labels=[run.label]), static=True)
    rec.log(f"{entity}/vehicle", rr.Points2D.from_fields(colors=[run.color], radii=[radius_px]), static=True)
    rec.send_columns(f"{entity}/vehicle", indexes=_indexes(rr, tab.t.to_numpy()[ok], start_ns),
                     columns=rr.Points2D.columns(positions=xy))
    return int(ok.sum())


def _series(rec, rr, name, key, run, values, start_ns, width=1.5):
    ok = np.isfinite(values)
    entity = f"series/{name}/{key}"
    rec.log(entity, rr.SeriesLines(colors=[run.color], widths=[width], names=[run.label]), static=True)
    rec.send_columns(entity, indexes=_indexes(rr, run.table.t.to_numpy()[ok], start_ns),
                     columns=rr.Scalars.columns(scalars=values[ok]))
    return int(ok.sum())


def render(res, rec) -> dict[str, int]:
    """Log everything into the RecordingStream `rec`; returns rows sent per entity."""
    import rerun as rr

    rows: dict[str, int] = {}
    start_ns = res.start_utc_ns
    runs = [("logged", res.logged), ("predicted", res.predicted), ("open_loop", res.open_loop)]
    runs += [(f"what_if/{k}", run) for k, run in enumerate(res.what_if)]
    for name, run in runs:
        rows[f"map/{name}/vehicle"] = _path(rec, rr, f"map/{name}", run, start_ns)
    tn, te = res.target["n"], res.target["e"]
    rec.log("map/target", rr.Points2D(_en([tn], [te]), colors=[(255, 60, 60)], radii=[0.4], labels=["target"]),
            static=True)
    ang = np.linspace(0, 2 * math.pi, 181)
    circle = _en(tn + res.radius_m * np.cos(ang), te + res.radius_m * np.sin(ang))
    rec.log("map/radius", rr.LineStrips2D([circle], colors=[(255, 60, 60)], radii=[0.04],
                                          labels=[f"{res.radius_m:g} m"]), static=True)
    lg = res.logged.table
    f0 = lg.iloc[0]
    rec.log("map/fault", rr.Points2D(_en([f0.x], [f0.y]), colors=[(255, 200, 0)], radii=[0.5], labels=["fault"]),
            static=True)
    sw_t = res.logged.switch_times
    if sw_t.size:
        sx = np.interp(sw_t, lg.t, lg.x)
        sy = np.interp(sw_t, lg.t, lg.y)
        rec.log("map/switches", rr.Points2D(_en(sx, sy), colors=[(200, 200, 255)], radii=[0.12]), static=True)
        rows["map/switches"] = int(sw_t.size)
    cn, ce = res.current
    if math.hypot(cn, ce) > 0:
        scale = 600.0  # m per (m/s): 1 cm/s -> 6 m arrow
        rec.log("map/current", rr.Arrows2D(origins=_en([f0.x], [f0.y]), vectors=np.array([[ce * scale, -cn * scale]]),
                                           colors=[(120, 200, 255)],
                                           labels=[f"current {100 * math.hypot(cn, ce):.1f} cm/s"]), static=True)
    d_all = {}
    for name, run in runs:
        tab = run.table
        for q in ("u", "v", "r", "a_p", "a_s"):
            if q in tab.columns:
                rows[f"series/{q}/{name}"] = _series(rec, rr, q, name, run, tab[q].to_numpy(float), start_ns)
        d = np.hypot(tab.x.to_numpy() - tn, tab.y.to_numpy() - te)
        d_all[name] = d
        rows[f"series/distance/{name}"] = _series(rec, rr, "distance", name, run, d, start_ns)
    pe = res.position_error
    rec.log("series/position_error/closed_loop", rr.SeriesLines(colors=[res.predicted.color], names=["|logged - predicted|"]),
            static=True)
    ok = np.isfinite(pe.error_m.to_numpy())
    rec.send_columns("series/position_error/closed_loop", indexes=_indexes(rr, pe.t.to_numpy()[ok], start_ns),
                     columns=rr.Scalars.columns(scalars=pe.error_m.to_numpy()[ok]))
    rows["series/position_error/closed_loop"] = int(ok.sum())
    # Phases: a text log, and a marker series on the distance plot.
    times = np.array([p[0] for p in res.phases])
    rec.send_columns("phases", indexes=_indexes(rr, times, start_ns),
                     columns=rr.TextLog.columns(text=[p[1] for p in res.phases], level=["INFO"] * len(res.phases)))
    rows["phases"] = len(res.phases)
    marks = np.interp(times, res.logged.table.t, d_all["logged"])
    rec.log("series/distance/phases", rr.SeriesPoints(colors=[(255, 200, 0)], markers=["diamond"], marker_sizes=[6],
                                                      names=["phase"]), static=True)
    rec.send_columns("series/distance/phases", indexes=_indexes(rr, times, start_ns),
                     columns=rr.Scalars.columns(scalars=marks))
    rows["series/distance/phases"] = len(res.phases)
    text = "\n".join(["# What happened", *[f"- {e}" for e in res.explanations]])
    rec.log("explanations", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)
    return rows


def open_recording(app_id: str, rrd: str | None, spawn: bool, connect: str | None, serve: bool, res):
    import rerun as rr

    rec = rr.RecordingStream(app_id, recording_id=None)
    bp = blueprint(res)
    if spawn:
        rec.spawn(default_blueprint=bp)
    elif connect:
        rec.connect_grpc(connect, default_blueprint=bp)
    elif serve:
        uri = rec.serve_grpc(default_blueprint=bp)
        rr.serve_web_viewer(connect_to=uri, open_browser=False)
        rec.served_uri = uri
    if rrd:
        rec.save(rrd, default_blueprint=bp)
    return rec


def close_recording(rec) -> None:
    rec.flush()
    rec.disconnect()


def verify_rrd(tmp, final, problem: str | None = None) -> None:
    """The closed recording at `tmp` is whole, or BadInputError (with `problem`, a failure
    already seen). The SDK writes on a thread of its own and only logs a failure, so a full
    disk once left a file without its footer under the final name; the bundled
    `rerun rrd verify` checks it before the file takes that name."""
    import shutil
    from pathlib import Path

    from .errors import BadInputError

    problem = problem or _rrd_problem(Path(tmp))
    if problem:
        why = "; no space left on the device" if shutil.disk_usage(Path(final).parent).free < 1 << 20 else ""
        raise BadInputError(f"--rrd {final}: the recording is incomplete ({problem}){why}; nothing was written")


def _rrd_problem(path) -> str | None:
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    if path.stat().st_size == 0:
        return "it is empty"
    exe = Path(sys.executable).parent / "rerun"
    cmd = str(exe) if exe.exists() else shutil.which("rerun")
    if not cmd:
        return None  # no checker installed: the file stands as the SDK wrote it
    try:
        res = subprocess.run([cmd, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120,
                             stdin=subprocess.DEVNULL)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if res.returncode == 0:
        return None
    lines = [ln.strip() for ln in res.stderr.splitlines() if ln.strip() and "Verification failed" not in ln]
    return (lines[-1] if lines else "it does not verify").replace(str(path), "").strip(' :"')
