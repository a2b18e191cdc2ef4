"""Rendering a ReplayResult to Rerun: the map (logged and predicted paths, target, radius,
switches, fault, current), time series logged against predicted, the phases, two timelines
(UTC log time and seconds since the fault) and a default blueprint.

Columnar logging only (`send_columns`); static styling once. The map shows East to the right
and North up (Rerun's 2-D y axis points down, so points are logged as (E, -N)).
"""
from __future__ import annotations

import math

import numpy as np

from . import palette

SINCE = "since_fault"
UTC = "utc"


def _en(x, y):
    return np.column_stack([np.asarray(y, float), -np.asarray(x, float)])


def _indexes(rr, t_since: np.ndarray, start_utc_ns: int | None):
    idx = [rr.TimeColumn(SINCE, duration=t_since)]
    if start_utc_ns is not None:
        idx.append(rr.TimeColumn(UTC, timestamp=(start_utc_ns + np.round(t_since * 1e9)).astype("datetime64[ns]")))
    return idx


TARGET_COLOR = palette.TARGET
FAULT_COLOR = palette.FAULT
CURRENT_COLOR = palette.CURRENT
GRID_COLOR = palette.GRID
FIX_COLOR = palette.FIX
SERIES_BEFORE_S = 10.0  # the time series open on this much before the fault ...
SERIES_AFTER_S = 120.0  # ... to this much after it
DRAW_ORDER = {"logged": 10.0, "open_loop": 15.0, "what_if": 20.0, "predicted": 30.0}  # predicted on top
SMOOTH_S = 5.0  # the logged line: a centred 5 s moving average of the fixes; the fixes themselves are dots
CURRENT_SCALE = 500.0  # map metres per m/s of current: 1 cm/s is a 5 m arrow
SERIES = (("distance", "distance to target [m]"), ("psi", "heading ψ [°, 0-360 from North]"), ("commands", "commands a_p, a_s [%]"),
          ("r", "yaw rate r [°/s]"), ("u", "surge u [m/s]"), ("v", "sway v [m/s]"),
          ("position_error", "position error, logged − predicted [m]"))


def _runs(res):
    return [("logged", res.logged), ("predicted", res.predicted), ("open_loop", res.open_loop)] + \
        [(f"what_if/{k}", run) for k, run in enumerate(res.what_if)]


def _bounds(res, whole: bool = False):
    """The map's opening frame, as (x_range, y_range) in the logged (E, -N) coordinates, with
    a margin: the homing (the logged and predicted paths from the fault on, the target and
    its radius), which is what an incident is about; `whole` adds the transit before the
    fault and every what-if (the view's double-click frames everything)."""
    xs, ys = [], []
    for name, run in _runs(res):
        if not whole and name not in ("logged", "predicted"):
            continue
        ok = np.isfinite(run.table.x.to_numpy()) & np.isfinite(run.table.y.to_numpy())
        xs.append(run.table.y.to_numpy()[ok])
        ys.append(-run.table.x.to_numpy()[ok])
    pre = pre_fault(res) if whole else None
    if pre is not None:
        xs.append(pre[2])
        ys.append(-pre[1])
    xs.append(np.array([res.target["e"] - res.radius_m, res.target["e"] + res.radius_m]))
    ys.append(np.array([-res.target["n"] - res.radius_m, -res.target["n"] + res.radius_m]))
    x, y = np.concatenate(xs), np.concatenate(ys)
    span = max(float(np.ptp(x)), float(np.ptp(y)), 10.0)
    m = 0.12 * span
    return (float(x.min() - m), float(x.max() + m)), (float(y.min() - m), float(y.max() + m))


def _distance_range(res):
    """The distance panel's y range: from 0 to the largest distance of the whole log (so
    nothing is clipped when the whole log is framed), and at least 1.7 times the largest one in
    the opening window, which leaves the top of the panel to the legend."""
    tn, te = res.target["n"], res.target["e"]
    d_all, d_win = [res.radius_m], [res.radius_m]
    for _, run in _runs(res):
        tab = run.table
        d = np.hypot(tab.x.to_numpy(float) - tn, tab.y.to_numpy(float) - te)
        t = tab.t.to_numpy(float)
        d_all.append(np.nanmax(d, initial=0.0))
        d_win.append(np.nanmax(d[(t >= -SERIES_BEFORE_S) & (t <= SERIES_AFTER_S)], initial=0.0))
    pre = pre_fault(res)
    if pre is not None:
        d = np.hypot(pre[1] - tn, pre[2] - te)
        d_all.append(np.nanmax(d, initial=0.0))
        d_win.append(np.nanmax(d[pre[0] >= -SERIES_BEFORE_S], initial=0.0))
    return (0.0, float(max(1.05 * max(d_all), 1.7 * max(d_win))))


_SERIES_COLUMN = {"u": ("u", 1.0), "v": ("v", 1.0), "r": ("r", 180 / math.pi), "commands": ("a_p", 1.0)}


def _y_range(res, key):
    """A fixed y range for the yaw rate, surge, sway and commands: the whole log's values of
    every run (0.1 to 99.9 percentiles) with a margin, so an odd spike does not set the scale
    and the extreme values do not sit on the panel's edge; None (automatic) for the rest."""
    if key not in _SERIES_COLUMN:
        return None
    col, scale = _SERIES_COLUMN[key]
    vals = [run.table[col].to_numpy(float) * scale for _, run in _runs(res) if col in run.table.columns]
    vals = np.concatenate(vals) if vals else np.array([])
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return None
    lo, hi = float(np.percentile(vals, 0.1)), float(np.percentile(vals, 99.9))
    pad = 0.1 * max(hi - lo, 1e-3)
    return (lo - pad, hi + pad)


def blueprint(res):
    import rerun.blueprint as rrb

    x_range, y_range = _bounds(res)
    whole = rrb.VisibleTimeRange(SINCE, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    pre = pre_fault(res)
    t_first = float(pre[0][0]) if pre is not None else 0.0
    t_last = float(res.logged.table.t.iloc[-1])
    # open on the first minutes after the fault, where logged and predicted can be told apart
    # turn by turn (the whole log is a double-click away): 20 minutes of an oscillating
    # channel is a solid comb
    span = rrb.TimeRange(start=rrb.TimeRangeBoundary.absolute(seconds=max(t_first, -SERIES_BEFORE_S)),
                         end=rrb.TimeRangeBoundary.absolute(seconds=min(t_last, SERIES_AFTER_S)))
    no_dvl = not {"u", "v"} <= set(res.logged.table.columns)
    maps = [rrb.Spatial2DView(origin="map", name="map: x East, y −North [m] (North up)",
                              visual_bounds=rrb.VisualBounds2D(x_range=x_range, y_range=y_range))]
    geo = _geo_origin(res)
    if geo is not None:  # the same runs on map tiles; the tiles need the network, the metric view does not
        lat0 = geo[0]
        span_m = max(x_range[1] - x_range[0], y_range[1] - y_range[0])
        zoom = math.log2(156543.03 * math.cos(math.radians(lat0)) * 800 / max(span_m, 1.0))
        maps.append(rrb.MapView(origin="geo", name="geographic map (tiles need the network)",
                                zoom=float(min(max(zoom, 1.0), 21.0))))
    views = {}
    for key, title in SERIES:
        if key in ("u", "v") and no_dvl:
            title += " (not logged: no DVL; predicted only)"
        y_range = _distance_range(res) if key == "distance" else _y_range(res, key)
        views[key] = rrb.TimeSeriesView(
            origin=f"series/{key}", name=title, time_ranges=[whole],
            axis_x=rrb.TimeAxis(view_range=span),  # linked (LinkToGlobal), they open on ±30 s of the cursor (0.47)
            axis_y=rrb.ScalarAxis(range=y_range) if y_range else None,  # an empty axis is a dropped chunk
            plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.RightTop, visible=key == "distance"))
    # yaw rate, surge and sway share a slot (tabs), so every panel is tall enough for the
    # numbers on its axis: Rerun's plots put grid lines at powers of ten only, and label them
    # only where they are 20-30 px apart
    series = [views["distance"], views["psi"], views["commands"],
              rrb.Tabs(views["r"], views["u"], views["v"], active_tab=0), views["position_error"]]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Tabs(*maps, active_tab=0) if len(maps) > 1 else maps[0],
                rrb.Horizontal(rrb.TextDocumentView(origin="explanations", name="what happened"),
                               rrb.TextLogView(origin="phases", name="phases", columns=rrb.archetypes.TextLogColumns(
                                   text_log_columns=[rrb.components.TextLogColumn(k, visible=k == "Body")
                                                     for k in ("EntityPath", "LogLevel", "Body")])),
                               column_shares=[1, 1]),
                row_shares=[3, 1]),
            rrb.Vertical(*series, row_shares=[3, 2, 2, 3, 2]),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=SINCE, state="collapsed"),
        collapse_panels=True,
    )


def _geo_origin(res):
    org = (getattr(res, "log_table", None) is not None and (res.log_table.attrs or {}).get("origin")) or None
    if not org or org.get("lat") is None or org.get("lon") is None:
        return None
    return float(org["lat"]), float(org["lon"])


def _latlon(org, x, y):
    import pymap3d

    lat, lon, _ = pymap3d.ned2geodetic(np.asarray(x, float), np.asarray(y, float), 0.0, org[0], org[1], 0.0)
    return np.column_stack([lat, lon])


def _geo(rec, rr, res, runs, start_ns) -> int:
    """The runs as GeoLineStrings, the vehicles over time as GeoPoints, the target and the
    fault; for Rerun's MapView. Returns the logged vehicle's rows."""
    org = _geo_origin(res)
    if org is None:
        return 0
    n = 0
    for name, run in runs:
        tab = run.table
        t, x, y = tab.t.to_numpy(), tab.x.to_numpy(float), tab.y.to_numpy(float)
        ok = np.isfinite(x) & np.isfinite(y)
        if name == "logged":
            x, y = moving_average(t, x, SMOOTH_S), moving_average(t, y, SMOOTH_S)
        ll = _latlon(org, x[ok], y[ok])
        rec.log(f"geo/{name}/path", rr.GeoLineStrings(lat_lon=[ll], colors=[run.color], radii=[rr.Radius.ui_points(2.5)]),
                static=True)
        rec.log(f"geo/{name}/vehicle", rr.GeoPoints.from_fields(colors=[run.color], radii=[rr.Radius.ui_points(7.0)]),
                static=True)
        rec.send_columns(f"geo/{name}/vehicle", indexes=_indexes(rr, t[ok], start_ns),
                         columns=rr.GeoPoints.columns(positions=ll))
        if name == "logged":
            n = int(ok.sum())
    ll = _latlon(org, [res.target["n"]], [res.target["e"]])
    rec.log("geo/target", rr.GeoPoints(lat_lon=ll, colors=[TARGET_COLOR], radii=[rr.Radius.ui_points(9.0)]), static=True)
    ang = np.linspace(0, 2 * math.pi, 181)
    circle = _latlon(org, res.target["n"] + res.radius_m * np.cos(ang), res.target["e"] + res.radius_m * np.sin(ang))
    rec.log("geo/radius", rr.GeoLineStrings(lat_lon=[circle], colors=[TARGET_COLOR], radii=[rr.Radius.ui_points(1.5)]),
            static=True)
    f0 = res.logged.table.iloc[0]
    rec.log("geo/fault", rr.GeoPoints(lat_lon=_latlon(org, [f0.x], [f0.y]), colors=[FAULT_COLOR],
                                      radii=[rr.Radius.ui_points(9.0)]), static=True)
    return n


def pre_fault(res):
    """(t since fault, x, y, psi, a_p, a_s) of the log before the fault, or None."""
    df = getattr(res, "log_table", None)
    if df is None or not len(df):
        return None
    t = df.t.to_numpy() - res.fault_s
    pre = t < 0
    if not pre.any():
        return None
    col = lambda c: df[c].to_numpy(float)[pre] if c in df.columns else np.full(int(pre.sum()), np.nan)  # noqa: E731
    return t[pre], col("x"), col("y"), col("psi"), col("a_p"), col("a_s")


def compass_deg(psi):
    """Heading in degrees as a compass reads it, [0, 360)."""
    return np.degrees(psi) % 360.0


def moving_average(t, v, window_s):
    ok = np.isfinite(v)
    if ok.sum() < 3:
        return v
    dt = float(np.median(np.diff(t[ok])))
    k = max(1, int(round(window_s / max(dt, 1e-3))) | 1)
    vv = np.interp(t, t[ok], v[ok])
    pad = np.pad(vv, k // 2, mode="edge")
    return np.convolve(pad, np.ones(k) / k, mode="valid")[: t.size]


def _grid(rec, rr, res):
    """A faint metre grid, labelled, and a north arrow: the map's scale."""
    (x0, x1), (y0, y1) = _bounds(res)  # the opening frame (the homing): its step and its labels
    (wx0, wx1), (wy0, wy1) = _bounds(res, whole=True)  # the lines reach over the whole log
    span = max(x1 - x0, y1 - y0)
    step = 10.0 if span <= 150 else 50.0 if span <= 600 else 100.0 if span <= 1500 else 500.0
    while (wx1 - wx0) / step + (wy1 - wy0) / step > 4000:
        step *= 2
    inset = 0.03 * span  # labels inside the frame, not clipped at its edge
    lines, anchors, labels = [], [], []
    for e in np.arange(math.ceil(wx0 / step) * step, wx1, step):
        lines.append([[e, wy0], [e, wy1]])
        if x0 <= e <= x1:
            anchors.append([e, y1 - inset])
            labels.append(f"E {e + 0.0:+.0f} m")
    for ny in np.arange(math.ceil(wy0 / step) * step, wy1, step):
        lines.append([[wx0, ny], [wx1, ny]])
        if y0 <= ny <= y1:
            anchors.append([x0 + inset, ny])
            labels.append(f"N {-ny + 0.0:+.0f} m")
    rec.log("map/grid/lines", rr.LineStrips2D(lines, colors=[GRID_COLOR], radii=[0.02 * step / 10]), static=True)
    rec.log("map/grid/labels", rr.Points2D(anchors, radii=[0.0], colors=[GRID_COLOR], labels=labels,
                                           show_labels=True), static=True)
    size = 0.08 * span
    rec.log("map/north", rr.Arrows2D(origins=[[x0 + size, y0 + 2.2 * size]], vectors=[[0.0, -size]],
                                     colors=[(128, 128, 128)], radii=[0.01 * span], labels=["N"], show_labels=True),
            static=True)
    return step


def _label_spot(xy, placed, target) -> int:
    """The index of the point of `xy` furthest from every spot in `placed` and from `target`,
    among its first two thirds (the end of every run is on the target)."""
    n = max(1, (2 * len(xy)) // 3)
    cand = np.arange(0, n, max(1, n // 400))
    others = np.array(placed + [target], float)
    d = np.min(np.hypot(xy[cand, None, 0] - others[None, :, 0], xy[cand, None, 1] - others[None, :, 1]), axis=1)
    return int(cand[int(np.argmax(d))])


def _path(rec, rr, entity, run, start_ns, placed, target, smooth=False):
    tab = run.table
    t = tab.t.to_numpy()
    x, y = tab.x.to_numpy(float), tab.y.to_numpy(float)
    ok = np.isfinite(x) & np.isfinite(y)
    if smooth:  # the logged fixes as faint dots, a smoothed line on top
        rec.log(f"{entity}/fixes", rr.Points2D(_en(x[ok], y[ok]), colors=[FIX_COLOR], radii=[0.035]), static=True)
        x, y = moving_average(t, x, SMOOTH_S), moving_average(t, y, SMOOTH_S)
    xy = _en(x[ok], y[ok])
    order = DRAW_ORDER.get(entity.split("/")[1] if "/" in entity else entity, 20.0)
    # the predicted path over the thicker logged one, not hidden under it
    rec.log(f"{entity}/path", rr.LineStrips2D([xy], colors=[run.color], radii=[0.18 if smooth else 0.11],
                                              draw_order=order), static=True)
    # one label per path, placed along it where it is furthest from the labels already placed
    # and from the target (where every run converges)
    i = _label_spot(xy, placed, target)
    placed.append(xy[i])
    rec.log(f"{entity}/label", rr.Points2D(xy[i:i + 1], colors=[run.color], radii=[0.25], labels=[run.label],
                                           show_labels=True), static=True)
    # the vehicle now: a dot and its heading, large enough to follow while scrubbing
    psi = np.interp(t, t[np.isfinite(tab.psi.to_numpy(float))], tab.psi.to_numpy(float)[np.isfinite(tab.psi.to_numpy(float))])
    heading = _en(3.0 * np.cos(psi[ok]), 3.0 * np.sin(psi[ok]))
    idx = _indexes(rr, t[ok], start_ns)
    rec.log(f"{entity}/vehicle", rr.Points2D.from_fields(colors=[run.color], radii=[0.7]), static=True)
    rec.send_columns(f"{entity}/vehicle", indexes=idx, columns=rr.Points2D.columns(positions=xy))
    rec.log(f"{entity}/heading", rr.Arrows2D.from_fields(colors=[run.color], radii=[0.15]), static=True)
    rec.send_columns(f"{entity}/heading", indexes=idx, columns=rr.Arrows2D.columns(origins=xy, vectors=heading))
    return int(ok.sum())


def _series(rec, rr, name, key, run, t, values, start_ns, width=1.5):
    ok = np.isfinite(values)
    entity = f"series/{name}/{key}"
    rec.log(entity, rr.SeriesLines(colors=[run.color], widths=[width], names=[run.label]), static=True)
    rec.send_columns(entity, indexes=_indexes(rr, t[ok], start_ns), columns=rr.Scalars.columns(scalars=values[ok]))
    return int(ok.sum())


def _map(rec, rr, res, runs, start_ns, pre, rows) -> None:
    """The map: the runs' paths, the transit before the fault, target, radius, fault,
    switches and the current's arrow."""
    _grid(rec, rr, res)
    placed: list = []  # label spots so far: the fault's and the radius's first, then one per path
    tgt = _en([res.target["n"]], [res.target["e"]])[0]
    f0 = res.logged.table.iloc[0]
    placed.append(_en([f0.x], [f0.y])[0])
    a_lbl = math.radians(135.0)  # the radius label on the circle, South-East of the target, not on it
    radius_spot = _en([res.target["n"] + res.radius_m * math.cos(a_lbl)], [res.target["e"] + res.radius_m * math.sin(a_lbl)])
    placed.append(radius_spot[0])
    for name, run in runs:
        rows[f"map/{name}/vehicle"] = _path(rec, rr, f"map/{name}", run, start_ns, placed, tgt, smooth=name == "logged")
    rows["geo/logged/vehicle"] = _geo(rec, rr, res, runs, start_ns)
    if pre is not None:  # the transit before the fault, on the same timeline (negative since_fault)
        tp, xp, yp, psip, app, asp = pre
        ok = np.isfinite(xp) & np.isfinite(yp)
        sm = _en(moving_average(tp, xp, SMOOTH_S)[ok], moving_average(tp, yp, SMOOTH_S)[ok])
        rec.log("map/logged/transit", rr.LineStrips2D([sm], colors=[res.logged.color + (150,)], radii=[0.12],
                                                      labels=["logged, before the fault"]), static=True)
        rec.send_columns("map/logged/vehicle", indexes=_indexes(rr, tp[ok], start_ns),
                         columns=rr.Points2D.columns(positions=sm))
    tn, te = res.target["n"], res.target["e"]
    rec.log("map/target", rr.Points2D(_en([tn], [te]), colors=[TARGET_COLOR], radii=[0.6], labels=["target"],
                                      show_labels=True), static=True)
    ang = np.linspace(0, 2 * math.pi, 181)
    circle = _en(tn + res.radius_m * np.cos(ang), te + res.radius_m * np.sin(ang))
    rec.log("map/radius", rr.LineStrips2D([circle], colors=[TARGET_COLOR], radii=[0.06]), static=True)
    rec.log("map/radius_label", rr.Points2D(radius_spot, colors=[TARGET_COLOR], radii=[0.1],
                                            labels=[f"arrival radius {res.radius_m:g} m"], show_labels=True),
            static=True)
    lg = res.logged.table
    f0 = lg.iloc[0]
    rec.log("map/fault", rr.Points2D(_en([f0.x], [f0.y]), colors=[FAULT_COLOR], radii=[0.9],
                                     labels=[f"fault at {res.fault_s:.0f} s"], show_labels=True), static=True)
    sw_t = res.logged.switch_times
    if sw_t.size:
        sx = np.interp(sw_t, lg.t, lg.x)
        sy = np.interp(sw_t, lg.t, lg.y)
        rec.log("map/switches", rr.Points2D(_en(sx, sy), colors=[res.logged.color + (170,)], radii=[0.2]), static=True)
        sxy = _en(sx, sy)
        k = _label_spot(sxy, placed, tgt)  # not on the fault's label (the first switch is next to it)
        placed.append(sxy[k])
        rec.log("map/switches_label", rr.Points2D(sxy[k:k + 1], radii=[0.2], colors=[res.logged.color],
                                                  labels=[f"logged switches ({sw_t.size})"], show_labels=True),
                static=True)
        rows["map/switches"] = int(sw_t.size)
    cn, ce = res.current
    if math.hypot(cn, ce) > 0:
        (bx0, bx1), (by0, by1) = _bounds(res)  # drawn in the map's top-right corner, like a legend
        corner = np.array([[bx1 - 0.25 * (bx1 - bx0), by0 + 0.08 * (by1 - by0)]])
        rec.log("map/current", rr.Arrows2D(origins=corner,
                                           vectors=np.array([[ce * CURRENT_SCALE, -cn * CURRENT_SCALE]]),
                                           colors=[CURRENT_COLOR], radii=[0.25],
                                           labels=[f"current {100 * math.hypot(cn, ce):.1f} cm/s (1 cm/s = "
                                                   f"{CURRENT_SCALE / 100:g} m)"], show_labels=True), static=True)


def _run_series(rec, rr, res, runs, start_ns, pre, rows):
    """Each run's u, v, r, heading, commands and distance over time; the logged distance."""
    tn, te = res.target["n"], res.target["e"]
    d_logged = None
    for name, run in runs:
        tab = run.table
        t = tab.t.to_numpy()
        width = 2.5 if name == "logged" else 1.5
        for q, col, scale in (("u", "u", 1.0), ("v", "v", 1.0), ("r", "r", 180 / math.pi)):
            if col in tab.columns:
                rows[f"series/{q}/{name}"] = _series(rec, rr, q, name, run, t, tab[col].to_numpy(float) * scale,
                                                     start_ns, width)
        rows[f"series/psi/{name}"] = _series(rec, rr, "psi", name, run, t, compass_deg(tab.psi.to_numpy(float)),
                                             start_ns, width)
        rows[f"series/commands/{name}"] = _series(rec, rr, "commands", name, run, t, tab.a_p.to_numpy(float),
                                                  start_ns, width)
        a_s = tab.a_s.to_numpy(float) if "a_s" in tab.columns else None
        if a_s is not None and np.nanmax(np.abs(a_s), initial=0) > 0:
            rows[f"series/commands/{name}_starboard"] = _series(rec, rr, "commands", f"{name}_starboard", run, t, a_s,
                                                                start_ns, width)
        d = np.hypot(tab.x.to_numpy() - tn, tab.y.to_numpy() - te)
        if name == "logged":
            d_logged = d
        rows[f"series/distance/{name}"] = _series(rec, rr, "distance", name, run, t, d, start_ns, width)
    if pre is not None:  # the log before the fault on the same plots
        tp, xp, yp, psip, app, asp = pre
        for q, v in (("psi", compass_deg(psip)), ("commands", app), ("distance", np.hypot(xp - tn, yp - te))):
            _series(rec, rr, q, "logged_transit", res.logged, tp, v, start_ns, 2.5)
        _series(rec, rr, "commands", "logged_transit_starboard", res.logged, tp, asp, start_ns, 2.5)
    return d_logged


def _marks(rec, rr, res, runs, start_ns, pre, rows, d_logged) -> None:
    """The radius line, the logged switches, the position error and the phases over time."""
    lg = res.logged.table
    sw_t = res.logged.switch_times
    t_all = res.logged.table.t.to_numpy()
    tr0 = float(pre[0][0]) if pre is not None else 0.0
    rec.log("series/distance/radius", rr.SeriesLines(colors=[TARGET_COLOR], widths=[1.0],
                                                     names=[f"arrival radius {res.radius_m:g} m"]), static=True)
    rec.send_columns("series/distance/radius", indexes=_indexes(rr, np.array([tr0, float(t_all[-1])]), start_ns),
                     columns=rr.Scalars.columns(scalars=[res.radius_m, res.radius_m]))
    if sw_t.size:
        rec.log("series/commands/switches", rr.SeriesPoints(colors=[res.logged.color], markers=["circle"],
                                                            marker_sizes=[2.5], names=["logged switches"]), static=True)
        rec.send_columns("series/commands/switches", indexes=_indexes(rr, sw_t, start_ns),
                         columns=rr.Scalars.columns(scalars=np.interp(sw_t, lg.t, lg.a_p.to_numpy(float))))
    pe = res.position_error
    rec.log("series/position_error/closed_loop", rr.SeriesLines(colors=[res.predicted.color],
                                                                names=["|logged − predicted|"]), static=True)
    ok = np.isfinite(pe.error_m.to_numpy())
    rec.send_columns("series/position_error/closed_loop", indexes=_indexes(rr, pe.t.to_numpy()[ok], start_ns),
                     columns=rr.Scalars.columns(scalars=pe.error_m.to_numpy()[ok]))
    rows["series/position_error/closed_loop"] = int(ok.sum())
    # Phases: a text log, and markers on the distance plot.
    times = np.array([p[0] for p in res.phases])
    rec.send_columns("phases", indexes=_indexes(rr, times, start_ns),
                     columns=rr.TextLog.columns(text=[p[1] for p in res.phases], level=["INFO"] * len(res.phases)))
    rows["phases"] = len(res.phases)
    marks = np.interp(times, res.logged.table.t, d_logged)
    rec.log("series/distance/phases", rr.SeriesPoints(colors=[FAULT_COLOR], markers=["diamond"], marker_sizes=[6],
                                                      names=["phase"]), static=True)
    rec.send_columns("series/distance/phases", indexes=_indexes(rr, times, start_ns),
                     columns=rr.Scalars.columns(scalars=marks))
    rows["series/distance/phases"] = len(res.phases)


def render(res, rec) -> dict[str, int]:
    """Log everything into the RecordingStream `rec`; returns rows sent per entity.
    Stages: the map, the series of every run, the marks over time, the explanations."""
    import rerun as rr

    rows: dict[str, int] = {}
    start_ns = res.start_utc_ns
    if start_ns is not None:
        rec.send_recording_start_time_nanos(int(start_ns - res.fault_s * 1e9))
    runs = _runs(res)
    pre = pre_fault(res)
    _map(rec, rr, res, runs, start_ns, pre, rows)
    d_logged = _run_series(rec, rr, res, runs, start_ns, pre, rows)
    _marks(rec, rr, res, runs, start_ns, pre, rows, d_logged)
    text = "\n".join(["# What happened", *[f"- {e}" for e in res.explanations],
                      "", "Runs: " + ", ".join(run.label for _, run in runs) + "."])
    rec.log("explanations", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)
    return rows


def open_recording(app_id: str, rrd: str | None, spawn: bool, connect: str | None, res,
                   name: str | None = None, recording_id: str | None = None):
    """A recording stream to one sink: the .rrd file (`rrd`), or a live viewer (--spawn,
    --connect; --serve serves the finished file with the bundled server). The file and the live viewer each get a stream of their own under one
    recording id, so the file is closed and verified while the live one goes on serving
    (before, the file sink replaced the live one, which showed "No data available")."""
    import rerun as rr

    rec = rr.RecordingStream(app_id, recording_id=recording_id)
    bp = blueprint(res)
    if rrd:
        rec.set_sinks(rr.FileSink(rrd), default_blueprint=bp)
    elif spawn:
        rec.spawn(default_blueprint=bp)
    elif connect:
        rec.connect_grpc(connect, default_blueprint=bp)
    if name:
        rec.send_recording_name(name)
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

    problem = problem or rrd_problem(Path(tmp))
    if problem:
        why = "; no space left on the device" if shutil.disk_usage(Path(final).parent).free < 1 << 20 else ""
        raise BadInputError(f"--rrd {final}: the recording is incomplete ({problem}){why}; nothing was written")


def rrd_problem(path) -> str | None:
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
