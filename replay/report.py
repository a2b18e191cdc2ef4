"""Reports to attach to a ticket: one self-contained HTML file (figures inline as SVG, styles
inline, no script and no external request) or a PDF, for a replayed incident or a
calibration trial. Figures are drawn with matplotlib (Agg).

Same input, same output: no wall-clock time is written (the log's own UTC span is), SVG ids
are salted with a constant and the PDF carries no creation date.
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import palette
from .render import SMOOTH_S, compass_deg, moving_average, pre_fault

FORMATS = (".html", ".htm", ".pdf")


@dataclass(frozen=True)
class Provenance:
    files: list[tuple[str, int, str]]  # (path, bytes, SHA-256)
    fmt: str
    utc_start: str | None
    utc_end: str | None
    duration_s: float
    rows: int
    command: str
    version: str
    recovery: str | None = None


def _esc(text) -> str:
    """HTML-escaped, with control characters and bidi overrides (U+202E turns a name's tail
    around) shown as escapes: names in a report come from the log."""
    import html

    from .io_util import printable

    return html.escape(printable(str(text)))


def log_files(paths) -> list[Path]:
    """The files a log is made of: the files given, and every file inside a folder given
    (a rosbag2 folder, a set of split bags), in name order."""
    out: list[Path] = []
    for p in map(Path, paths):
        out += sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p]
    return out


def provenance(paths, df, fmt: str, command: str) -> Provenance:
    from . import __version__

    from .logs.table import sha256

    # the digests ingest already made (hashed while it parsed), the rest (a folder's other files) here
    known = {s_["path"]: s_["sha256"] for s_ in (df.attrs or {}).get("sources") or [] if s_.get("sha256")}
    files = [(str(p), p.stat().st_size, known.get(str(p)) or sha256(p)) for p in log_files(paths)]
    start = (df.attrs or {}).get("start_utc_ns")
    t = df.t.to_numpy(float) if len(df) else np.zeros(1)
    dur = float(t[-1] - t[0])
    iso = lambda ns: np.datetime_as_string(np.datetime64(int(ns), "ns"), unit="ms") + "Z"  # noqa: E731
    rec = (df.attrs or {}).get("recovery")
    return Provenance(files, fmt, iso(start + t[0] * 1e9) if start is not None else None,
                      iso(start + t[-1] * 1e9) if start is not None else None, dur, len(df), command, __version__,
                      rec if rec and "damaged" in str(rec) else None)


# ---------------------------------------------------------------- figures

def _mpl():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    plt.rcParams.update({"svg.hashsalt": "auv-replay", "svg.fonttype": "none", "font.size": 9,
                         "axes.grid": True, "grid.alpha": 0.35, "axes.spines.top": False,
                         "axes.spines.right": False, "figure.dpi": 100,
                         # names from the log are text, never mathtext: '$\\frac{a}{b}$' in a file
                         # name is printed as it is, and 'run_$1_$2' no longer fails the PDF
                         "text.parse_math": False})
    return plt


HEADING_WINDOW_S = 120.0
MAX_POINTS = 4000  # per drawn series: more is not seen at a report's size, only weighs the file


def _thin(*arrays, n: int = MAX_POINTS):
    """Every k-th sample so that at most `n` remain (lines are also simplified by matplotlib)."""
    k = max(1, -(-arrays[0].size // n))
    return [a[::k] for a in arrays]


def _wrapped_line(deg):
    """A 0-360 heading with a gap (NaN) where it wraps, so no line crosses the plot."""
    out = np.asarray(deg, float).copy()
    if out.size > 1:
        jump = np.abs(np.diff(out)) > 180
        out[1:][jump] = np.nan
    return out


def _rgb(c):
    return tuple(v / 255 for v in c[:3])


def _map_axes(ax):
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("East [m]")
    ax.set_ylabel("North [m]")


def _current_arrow(ax, n, e, se=None):
    """The current as an arrow in the upper right corner of the axes, scaled to a fifth of the
    axes' width, with its value in words."""
    sp = math.hypot(n, e)
    if sp <= 0:
        return
    ax.annotate("", xy=(0.9 + 0.08 * e / sp, 0.88 + 0.08 * n / sp), xytext=(0.9, 0.88), xycoords="axes fraction",
                arrowprops={"arrowstyle": "-|>", "color": _rgb(palette.CURRENT), "lw": 2})
    ax.text(0.9, 0.78, f"current\n{100 * sp:.1f} cm/s\ntoward {math.degrees(math.atan2(e, n)) % 360:.0f}°",
            transform=ax.transAxes, ha="center", va="top", fontsize=8, color="0.25")


def _replay_runs(res):
    return [("logged", res.logged), ("predicted", res.predicted), ("open loop", res.open_loop)] + \
        [(r.label, r) for r in res.what_if]


def _replay_map(res, plt, pre, figs) -> None:
    """The map: the homing, enlarged (left, the larger panel), and the whole log."""
    runs = _replay_runs(res)
    tn, te = res.target["n"], res.target["e"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 5.8), gridspec_kw={"width_ratios": [1.6, 1]})
    axes = axes[::-1]  # drawn as [whole, homing]; the homing is the left panel
    for ia, ax in enumerate(axes):
        if pre is not None:
            tp, xp, yp = pre[0], pre[1], pre[2]
            ok = np.isfinite(xp) & np.isfinite(yp)
            ax.plot(*_thin(moving_average(tp, yp, SMOOTH_S)[ok], moving_average(tp, xp, SMOOTH_S)[ok]), ls="--",
                    lw=1.2, color=_rgb(res.logged.color), alpha=0.7, label="logged, before the fault")
        for k, (label, run) in enumerate(runs):
            tab = run.table
            t, x, y = tab.t.to_numpy(float), tab.x.to_numpy(float), tab.y.to_numpy(float)
            ok = np.isfinite(x) & np.isfinite(y)
            if k == 0:
                ax.plot(*_thin(y[ok], x[ok]), ".", ms=1.2, color="0.6", alpha=0.5, zorder=1, label="logged fixes")
                x, y = moving_average(t, x, SMOOTH_S), moving_average(t, y, SMOOTH_S)
                label = f"logged ({SMOOTH_S:g} s moving average)"
            ax.plot(*_thin(y[ok], x[ok]), lw=2.0 if k == 0 else 1.1, color=_rgb(run.color), label=label,
                    zorder=5 if k == 0 else 3)
        ang = np.linspace(0, 2 * math.pi, 181)
        ax.plot(te + res.radius_m * np.sin(ang), tn + res.radius_m * np.cos(ang), color=_rgb(palette.TARGET), lw=1,
                label=f"arrival radius {res.radius_m:g} m")
        ax.plot([te], [tn], "+", ms=12, mew=2, color=_rgb(palette.TARGET), label="target", zorder=7)
        f0 = res.logged.table.iloc[0]
        ax.plot([f0.y], [f0.x], "X", ms=9, color=_rgb(palette.FAULT), label=f"fault at {res.fault_s:.0f} s", zorder=6)
        _map_axes(ax)
        if ia == 0:
            ax.set_title("the whole log")
            _current_arrow(ax, *res.current)
        else:  # the homing: the logged and predicted paths after the fault, and the arrival circle (a
            # what-if that wanders off would zoom it out: it is on the whole log's panel)
            xs = np.concatenate([r.table.x.to_numpy(float) for _, r in runs[:2]] + [[tn - res.radius_m, tn + res.radius_m]])
            ys = np.concatenate([r.table.y.to_numpy(float) for _, r in runs[:2]] + [[te - res.radius_m, te + res.radius_m]])
            ok = np.isfinite(xs) & np.isfinite(ys)
            (x0, x1), (y0, y1) = np.percentile(xs[ok], [0, 100]), np.percentile(ys[ok], [0, 100])
            half = 0.55 * max(x1 - x0, y1 - y0, 2 * res.radius_m)
            cx_, cy_ = (x0 + x1) / 2, (y0 + y1) / 2
            ax.set_xlim(cy_ - half, cy_ + half)
            ax.set_ylim(cx_ - half, cx_ + half)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title("after the fault (enlarged)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=7.5, frameon=False)
    fig.suptitle("Track: logged against the model's predictions", fontsize=10)
    fig.tight_layout(rect=(0, 0.13, 1, 1))
    figs.append(("The map, North up, East right, in metres of the log's frame; left, the homing enlarged; right, the whole log. "
                 f"The logged fixes are grey dots; the logged line is their {SMOOTH_S:g} s moving average.", fig))



def _replay_series(res, plt, pre, figs) -> None:
    """Distance to the target over the whole log; the heading over the first minutes."""
    runs = _replay_runs(res)
    tn, te = res.target["n"], res.target["e"]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 6.0))
    pre_s = 30.0
    head_to = HEADING_WINDOW_S
    for k, (label, run) in enumerate(runs):
        tab = run.table
        t = tab.t.to_numpy(float)
        d = np.hypot(tab.x.to_numpy(float) - tn, tab.y.to_numpy(float) - te)
        lw = 1.8 if k == 0 else 1.0
        a1.plot(*_thin(t, d), color=_rgb(run.color), lw=lw, label=label, zorder=5 if k == 0 else 3)
        w = t <= head_to
        a2.plot(t[w], _wrapped_line(compass_deg(tab.psi.to_numpy(float)[w])), color=_rgb(run.color), lw=lw,
                zorder=5 if k == 0 else 3)
    if pre is not None:
        tp, xp, yp, psip = pre[:4]
        a1.plot(*_thin(tp, np.hypot(xp - tn, yp - te)), color=_rgb(res.logged.color), lw=1.2, ls="--",
                label="logged, before the fault")
        w = tp >= -pre_s
        a2.plot(tp[w], _wrapped_line(compass_deg(psip[w])), color=_rgb(res.logged.color), lw=1.2, ls="--")
    a1.axhline(res.radius_m, color=_rgb(palette.TARGET), lw=0.8, label=f"arrival radius {res.radius_m:g} m")
    for ax_ in (a1, a2):
        ax_.axvline(0.0, color=_rgb(palette.FAULT), lw=0.8)
    a1.set_ylabel("distance to target [m]")
    a1.set_xlabel("time since the fault [s]")
    a1.legend(fontsize=7.5, loc="upper right")
    a2.set_ylabel("heading ψ [° from North]")
    a2.set_ylim(0, 360)
    a2.set_yticks([0, 90, 180, 270, 360])
    a2.set_xlim(-pre_s if pre is not None else 0.0, head_to)
    a2.set_xlabel(f"time since the fault [s] (heading: the first {head_to:.0f} s)")
    fig.tight_layout()
    figs.append((f"Top: distance to the target over the whole log. Bottom: the heading over the first {head_to:.0f} s "
                 "after the fault, where logged and predicted can be told apart turn by turn. The fault is the "
                 "vertical line at 0 s.", fig))


def replay_figures(res) -> list[tuple[str, object]]:
    """(caption, matplotlib Figure) for an incident: the map, and distance and heading over time."""
    plt = _mpl()
    figs: list = []
    pre = pre_fault(res)
    _replay_map(res, plt, pre, figs)
    _replay_series(res, plt, pre, figs)
    return figs


def calibration_figures(cal, df) -> list[tuple[str, object]]:
    """The spiral with the period centroids and the fitted drift line; the centroids over time
    with their lines; the switching periods with the end of the transient."""
    plt = _mpl()
    d = cal.detail
    t, x, y = df.t.to_numpy(float), df.x.to_numpy(float), df.y.to_numpy(float)
    inwin = (t >= cal.window[0]) & (t <= cal.window[1]) & np.isfinite(x) & np.isfinite(y)
    settled = inwin & (t >= cal.transient_end)
    figs = []
    fig, ax = plt.subplots(figsize=(7.5, 6.2))
    ax.plot(*_thin(y[inwin & ~settled], x[inwin & ~settled]), ".", ms=1.2, color="0.7",
            label="before the transient ended")
    ax.plot(y[settled], x[settled], lw=0.6, color=_rgb(palette.LOGGED), label="spiral (used)")
    ct, cx, cy = d["centroid_t"], d["centroid_x"], d["centroid_y"]
    ax.plot(cy, cx, "o", ms=4, color=_rgb(palette.PREDICTED), label=f"period centroids ({ct.size})", zorder=5)
    rx, ry = d.get("replaced_x", np.array([])), d.get("replaced_y", np.array([]))
    if rx.size:
        ax.plot(*_thin(ry, rx), "x", ms=3.5, mew=0.8, color=_rgb(palette.FAULT), zorder=4,
                label=f"GPS fixes that jumped (multipath): {d.get('multipath_jumps', 0)}, replaced")
    vx, vy = d["drift"]  # as measured: the current is still in it
    tm = np.array([ct[0], ct[-1]])
    lx = cx.mean() + vx * (tm - ct.mean())
    ly = cy.mean() + vy * (tm - ct.mean())
    cur = cal.current
    if cur is None:
        ax.plot(ly, lx, "-", lw=1.6, color="k", zorder=6, label=f"fitted drift: V_f = {100 * cal.v_f:.2f} cm/s")
    else:
        # the drift Δψ and V_f come from: the measured one less the current, drawn from the same start
        ax.plot(ly, lx, "--", lw=1.2, color="0.45", zorder=6,
                label=f"drift as measured (with the current): {100 * math.hypot(vx, vy):.2f} cm/s")
        dt = tm[1] - tm[0]
        ax.plot([ly[0], ly[0] + (vy - cur.e) * dt], [lx[0], lx[0] + (vx - cur.n) * dt], "-", lw=1.8, color="k",
                zorder=7, label=f"drift less the current: V_f = {100 * cal.v_f:.2f} cm/s")
    # the switching axis through the first centroid, and the drift's angle from it
    L = 0.35 * max(np.ptp(x[inwin]), np.ptp(y[inwin]), 1.0)
    ax.annotate("", xy=(cy[0] + L * math.sin(cal.axis), cx[0] + L * math.cos(cal.axis)), xytext=(cy[0], cx[0]),
                arrowprops={"arrowstyle": "-|>", "color": _rgb(palette.OPEN_LOOP), "lw": 1.6})
    ax.text(cy[0] + 1.05 * L * math.sin(cal.axis), cx[0] + 1.05 * L * math.cos(cal.axis),
            f"switching axis σ = {math.degrees(cal.axis):.1f}°", color=_rgb(palette.OPEN_LOOP), fontsize=8)
    ax.set_title(f"Δψ = {math.degrees(cal.delta_psi):.2f}° from the switching axis to the drift"
                 + (" less the current" if cur is not None else ""))
    if cur is not None:
        _current_arrow(ax, cur.n, cur.e)
    _map_axes(ax)
    ax.legend(loc="lower left", fontsize=7.5, framealpha=0.9)
    fig.tight_layout()
    figs.append(("The spiral, North up, with the centroid of each whole period and the line fitted through "
                 "them" + (": less the measured current (solid), its direction from the switching axis is Δψ and its "
                           "speed V_f; dashed, the drift as measured, with the current in it." if cal.current is not None
                           else ": its direction from the switching axis is Δψ, its slope V_f (no current measured: any "
                                "current is in both)."), fig))

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.5, 5.4))
    a1.plot(ct, cx - cx.mean(), "o", ms=3, color=_rgb(palette.LOGGED), label="centroid N − mean")
    a1.plot(ct, cy - cy.mean(), "s", ms=3, color=_rgb(palette.PREDICTED), label="centroid E − mean")
    a1.plot(ct, vx * (ct - ct.mean()), color=_rgb(palette.LOGGED), lw=1)
    a1.plot(ct, vy * (ct - ct.mean()), color=_rgb(palette.PREDICTED), lw=1)
    a1.set_xlabel("time [s from log start]")
    a1.set_ylabel("position [m]")
    a1.legend(fontsize=7.5)
    up = d["up"]
    per = np.diff(up)
    k = np.arange(per.size)
    a2.plot(up[1:], per, ".-", lw=0.6, ms=3, color="0.3")
    a2.axvline(cal.transient_end, color=_rgb(palette.FAULT), lw=1, label=f"transient ended at {cal.transient_end:.1f} s")
    a2.axhline(cal.period, color=_rgb(palette.OPEN_LOOP), lw=0.8, ls="--", label=f"T = {cal.period:.2f} s")
    if per.size and k.size:
        med = float(np.median(per))
        a2.set_ylim(max(0.0, min(per.min(), med * 0.9)), min(per.max(), med * 1.6) * 1.02)
    a2.set_xlabel("time of the up-switch ending the period [s]")
    a2.set_ylabel("switching period [s]")
    a2.legend(fontsize=7.5)
    fig.tight_layout()
    figs.append(("Top: the period centroids against time, with the fitted lines (their slopes are the drift). "
                 "Bottom: each switching period; the periods before the transient ended are not used.", fig))
    return figs


# ---------------------------------------------------------------- documents

CSS = """body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,'DejaVu Sans',sans-serif;max-width:60rem;
margin:2rem auto;padding:0 1rem;color:#1b1b1b;line-height:1.45}h1{font-size:1.5rem;margin-bottom:.2rem}
h2{font-size:1.15rem;border-bottom:1px solid #ccc;padding-bottom:.2rem;margin-top:2rem}
.sub{color:#555;margin-top:0}table{border-collapse:collapse;margin:.5rem 0;font-variant-numeric:tabular-nums}
th,td{border-bottom:1px solid #ddd;padding:.25rem .7rem;text-align:right}th:first-child,td:first-child{text-align:left}
thead th{background:#f3f3f3}figure{margin:1rem 0}figure svg{width:100%;height:auto}figcaption{color:#555;font-size:.9rem}
.key{font-size:1.3rem;font-weight:600}.warn{color:#8a4b00}code{font-size:.9em;word-break:break-all}
@media print{body{margin:0;max-width:none}figure{break-inside:avoid}}"""


def _svg(fig) -> str:
    buf = io.StringIO()
    fig.savefig(buf, format="svg", metadata={"Date": None, "Creator": None})
    s = buf.getvalue()
    return s[s.index("<svg"):]


def _table(head, rows) -> str:
    h = "".join(f"<th>{_esc(str(c))}</th>" for c in head)
    b = "".join("<tr>" + "".join(f"<td>{_esc(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{b}</tbody></table>"


def _fmt_s(v):
    return "never" if v is None else f"{v:.0f} s"


def replay_sections(res, prov: Provenance) -> tuple[str, str, list]:
    """(title, subtitle, sections); a section is (heading, [(kind, payload)]) with kind in
    'p', 'ul', 'table' (head, rows), 'figures'."""
    runs = [("logged", res.logged), ("predicted", res.predicted), ("open loop", res.open_loop)] + \
        [(r.label, r) for r in res.what_if]
    m = [r.metrics for _, r in runs]
    rows = [
        [f"time to {res.radius_m:g} m"] + [_fmt_s(x.time_to_radius_s) for x in m],
        ["closest approach"] + [f"{x.closest_approach_m:.1f} m" for x in m],
        ["final orbit radius"] + [f"{x.final_radius_m:.1f} m" for x in m],
        ["last switch"] + [_fmt_s(x.last_switch_s) for x in m],
        ["switches"] + [f"{x.switches}" for x in m],
        ["distance travelled"] + [f"{x.distance_m:.0f} m" for x in m],
    ]
    c = res.controller
    tgt = res.target
    where = f"N {tgt['n']:.1f}, E {tgt['e']:.1f} m" + (f" ({tgt['lat']:.6f}, {tgt['lon']:.6f})" if tgt.get("lat") is not None else "")
    summary = [
        ("p", f"Fault at {res.fault_s:.1f} s from the log's start ({res.fault_source}); target {where}."),
        ("p", f"Onboard controller: a0 = {c['a0']:g} %, Δa = {c['da']:g} %, Δψ̂ = {c['dpsi_deg']:.1f}°, "
              f"{'continuous' if c.get('rate_hz') is None else format(c['rate_hz'], 'g') + ' Hz'}."),
        ("table", ([""] + [label for label, _ in runs], rows)),
        ("p", f"Position RMSE, logged against predicted, over the first {res.rmse_periods} periods: "
              f"{res.position_rmse_m:.1f} m."),
    ]
    why = [("ul", list(res.explanations) or ["nothing out of the ordinary was found"])]
    if res.warnings:
        why.append(("p", "Notes:"))
        why.append(("ul", list(res.warnings)))
    model = res.model or {}
    params = model.get("params") or {}
    se = model.get("param_stderr") or {}
    fixed = model.get("scale_fixed_by") or {}
    prow = [[k, f"{v:.5g}", "fixed" if k in fixed else f"± {se[k]:.2g}"
             if se.get(k) is not None and math.isfinite(se[k]) and se[k] > 0 else "—"] for k, v in params.items()]
    cur = [f"Current {100 * res.current[0]:.2f} N, {100 * res.current[1]:.2f} E cm/s ({res.current_source})"]
    if res.current_ci is not None:
        (n0, n1), (e0, e1) = res.current_ci
        cur.append(f"95 % CI N {100 * n0:.2f} … {100 * n1:.2f}, E {100 * e0:.2f} … {100 * e1:.2f} cm/s")
    mod = [("p", f"Model: {res.model_description}."), ("table", (["parameter", "value", "standard error"], prow)),
           ("p", "; ".join(cur) + ".")]
    lc = model.get("limit_cycle")
    if lc:
        bits = [f"Δψ = {lc['delta_psi_deg']:.2f}°" if "delta_psi_deg" in lc else None,
                f"V_f = {100 * lc['v_f']:.2f} cm/s" if "v_f" in lc else None,
                f"T = {lc['period_s']:.2f} s" if "period_s" in lc else None]
        mod.append(("p", f"The model's limit cycle at a0 = {lc.get('a0', c['a0']):g}, Δa = {lc.get('da', c['da']):g}: "
                         + ", ".join(b for b in bits if b) + "."))
    if model.get("nrmse"):
        mod.append(("p", "Fit residuals (NRMSE): " + ", ".join(f"{k} {v:.3f}" for k, v in model["nrmse"].items()) + "."))
    name = Path(prov.files[0][0]).name if prov.files else "log"
    return (f"Incident replay: {name}", _prov_line(prov),
            [("Summary", summary), ("What happened", why), ("Map", [("figures", 0)]),
             ("Distance and heading", [("figures", 1)]), ("Model and its uncertainty", mod),
             ("Provenance", _prov_items(prov))])


def _calibration_key(cal) -> list:
    j = cal.to_json()
    lo, hi = j["delta_psi_ci_deg"]
    key = [("p", f"Δψ = {j['delta_psi_deg']:.2f}° (95 % CI {lo:.2f} … {hi:.2f}°): the value to load onboard"
                 + ("." if cal.current is not None else
                    f" if the trial had no current (each cm/s unmeasured moves it by up to "
                    f"±{j['unmeasured_current_deg_per_cm_s']:.1f}°).")),
           ("table", (["quantity", "value", "95 % CI"], [
               ["Δψ", f"{j['delta_psi_deg']:.2f}°", f"{lo:.2f} … {hi:.2f}°"],
               ["V_f", f"{100 * cal.v_f:.2f} cm/s", f"{100 * cal.v_f_ci[0]:.2f} … {100 * cal.v_f_ci[1]:.2f} cm/s"],
               ["period T", f"{cal.period:.2f} s", f"over {cal.cycles} whole periods"],
               ["switching axis σ", f"{math.degrees(cal.axis):.2f}°", f"± {math.degrees(cal.axis_se):.2f}° (1 se)"],
               ["switch delay", f"{cal.switch_delay:.3f} s" if math.isfinite(cal.switch_delay) else "axis given", ""],
               ["transient ended", f"{cal.transient_end:.1f} s", "from log start"],
               ["commands", f"a0 = {cal.a0 if cal.a0 is not None else '?'}, Δa = {cal.da if cal.da is not None else '?'}",
                f"switches from the {cal.switch_source}"],
               ["window", f"{cal.window[0]:.1f} … {cal.window[1]:.1f} s", ""],
           ])),
           ("p", cal.positions_line() + ".")]
    if cal.current is not None:
        key.append(("p", f"Current {100 * cal.current.n:.2f} N, {100 * cal.current.e:.2f} E cm/s, from "
                         f"{cal.current.turns} turns at a constant command, taken out of V_f and Δψ."))
    return key


def _notes(cal) -> list:
    return [("ul", list(cal.warnings))] if cal.warnings else [("p", "None.")]


def _phase_row(i, p, r) -> list:
    head = [str(i), f"{p.start:.1f} … {p.end:.1f} s", f"{p.a0:g} / {p.da:g}"]
    c = r.calibration
    if c is None:
        return head + [f"not calibrated: {r.reason}", "", "", ""]
    j = c.to_json()
    lo, hi = j["delta_psi_ci_deg"]
    return head + [f"{j['delta_psi_deg']:.2f}° ({lo:.2f} … {hi:.2f})",
                   f"{100 * c.v_f:.2f} ({100 * c.v_f_ci[0]:.2f} … {100 * c.v_f_ci[1]:.2f}) cm/s",
                   f"{c.period:.2f} s", f"{c.cycles}"]


def calibration_sections(cal, prov: Provenance, trial=None) -> tuple[str, str, list]:
    """One calibration: its result, figures and notes. A trial of several level pairs: the
    phases in a table, the current, then a section for each spiral phase (its own table,
    figures and notes; figures numbered in phase order, as `calibration_report_figures` draws
    them)."""
    name = Path(prov.files[0][0]).name if prov.files else "log"
    if trial is None:
        body = [("Result", _calibration_key(cal)), ("Spiral", [("figures", 0)]),
                ("Drift and transient", [("figures", 1)]), ("Notes", _notes(cal))]
        return f"Calibration trial: {name}", _prov_line(prov), body + [("Provenance", _prov_items(prov))]
    number = {r.phase.start: k for k, r in enumerate(trial.phases)}
    rows = []
    for p in trial.all_phases or [r.phase for r in trial.phases]:
        if p.kind == "spiral":
            k = number[p.start]
            rows.append(_phase_row(k + 1, p, trial.phases[k]))
        else:
            what = f"constant command a_p = {p.levels[0]:g} (circles: the current)" if p.kind == "constant" \
                else "no single-thruster switching law (idle, manual or transit)"
            rows.append(["–", f"{p.start:.1f} … {p.end:.1f} s", "", what, "", "", ""])
    cur = trial.current
    if cur is not None:
        (n0, n1), (e0, e1) = cur.ci()
        cur_text = (f"Current {100 * cur.n:.2f} N, {100 * cur.e:.2f} E cm/s (95 % CI N {100 * n0:.2f} … {100 * n1:.2f}, "
                    f"E {100 * e0:.2f} … {100 * e1:.2f}), {trial.current_source}; taken out of every phase's V_f and Δψ.")
    else:
        cur_text = f"Current: {trial.current_source}; V_f and Δψ of every phase include it."
    n = len(trial.phases)
    body = [("Phases", [("p", f"{n} spiral phases, one for each level pair: each has the Δψ to load onboard for its "
                              "a0 and Δa, and a section of its own below."),
                        ("table", (["phase", "window", "a0 / Δa", "Δψ (95 % CI)", "V_f (95 % CI)", "T", "periods"],
                                   rows)),
                        ("p", cur_text)])]
    fig = 0
    for k, r in enumerate(trial.phases):
        p = r.phase
        head = f"Phase {k + 1}: a0 = {p.a0:g}, Δa = {p.da:g} ({p.start:.1f} … {p.end:.1f} s)"
        if r.calibration is None:
            body.append((head, [("p", f"Not calibrated: {r.reason}.")]))
            continue
        body.append((head, _calibration_key(r.calibration) + [("figures", fig), ("figures", fig + 1), ("p", "Notes:")]
                     + _notes(r.calibration)))
        fig += 2
    return (f"Calibration trial: {name} ({n} level pairs)", _prov_line(prov),
            body + [("Provenance", _prov_items(prov))])


def calibration_report_figures(cal, df, trial=None) -> list:
    """The figures of `calibration_sections`, in its order."""
    if trial is None:
        return calibration_figures(cal, df)
    return [f for r in trial.phases if r.calibration is not None for f in calibration_figures(r.calibration, df)]


def _prov_line(prov: Provenance) -> str:
    span = f"{prov.utc_start} – {prov.utc_end} UTC" if prov.utc_start else "no UTC clock in the log"
    return f"{span}; {prov.duration_s:.0f} s, {prov.rows:,} rows; auv-replay {prov.version}"


def _prov_items(prov: Provenance) -> list:
    items = [("table", (["file", "bytes", "SHA-256"], [[p, f"{n:,}", h] for p, n, h in prov.files])),
             ("p", f"Format {prov.fmt}; UTC span {prov.utc_start or '—'} to {prov.utc_end or '—'}; "
                   f"{prov.duration_s:.1f} s, {prov.rows:,} rows after ingest."),
             ("p", f"Made by auv-replay {prov.version} with: {prov.command}")]
    if prov.recovery:
        items.append(("p", f"The log was damaged: {prov.recovery}"))
    return items


def _html(title, sub, sections, figs) -> str:
    out = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
           '<meta name="viewport" content="width=device-width, initial-scale=1">',
           f"<title>{_esc(title)}</title><style>{CSS}</style></head><body>",
           f"<h1>{_esc(title)}</h1>", f'<p class="sub">{_esc(sub)}</p>']
    for head, items in sections:
        out.append(f"<h2>{_esc(head)}</h2>")
        for kind, payload in items:
            if kind == "p":
                out.append(f"<p>{_esc(payload)}</p>")
            elif kind == "ul":
                out.append("<ul>" + "".join(f"<li>{_esc(x)}</li>" for x in payload) + "</ul>")
            elif kind == "table":
                out.append(_table(*payload))
            elif kind == "figures":
                caption, fig = figs[payload]
                out.append(f"<figure>{_svg(fig)}<figcaption>{_esc(caption)}</figcaption></figure>")
    out.append("</body></html>\n")
    return "\n".join(out)


A4 = (8.27, 11.69)  # inches: every page of a PDF report, the figures' pages included
_MARGIN = 0.55  # inches, left and right
_TOP, _BOTTOM = 0.6, 0.5  # inches
_STYLE = {"title": (14, "bold"), "sub": (8, "normal"), "head": (11, "bold"), "text": (8.5, "normal"),
          "caption": (7.5, "normal"), "cell": (7.5, "normal"), "cellhead": (7.5, "bold")}
_LEAD = 1.45  # line height, in font sizes
_FONT = "DejaVu Sans"  # matplotlib's own font: it has every glyph the reports print (Δ, ψ, ±, …, −)


def _text_width(text: str, size: float, weight: str = "normal") -> float:
    """The width of `text` in points, as matplotlib will set it."""
    from matplotlib.font_manager import FontProperties
    from matplotlib.textpath import TextToPath

    prop = FontProperties(family=_FONT, size=size, weight=weight)
    return TextToPath().get_text_width_height_descent(text, prop, ismath=False)[0]


def _wrap_to(text: str, width_pt: float, size: float, weight: str = "normal") -> list[str]:
    """`text` in lines no wider than `width_pt`: at spaces where it can, anywhere where a word
    (a SHA-256, a path) is itself too wide."""
    out, line = [], ""
    for word in text.split(" "):
        trial = f"{line} {word}" if line else word
        if _text_width(trial, size, weight) <= width_pt:
            line = trial
            continue
        if line:
            out.append(line)
        line = ""
        while _text_width(word, size, weight) > width_pt and len(word) > 1:
            k = len(word)
            while k > 1 and _text_width(word[:k], size, weight) > width_pt:
                k -= 1
            out.append(word[:k])
            word = word[k:]
        line = word
    return out + ([line] if line or not out else [])


def table_layout(head, rows, width_pt: float, size: float = _STYLE["cell"][0]):
    """Column widths (points) for a table that fits `width_pt`, and each row's cells as wrapped
    lines: every column gets its natural width while they fit; then the widest columns are
    narrowed, in turn, to a share of what is left, and their cells wrap."""
    gap = 1.2 * size
    cells = [[str(c) for c in r] for r in [head, *rows]]
    n = len(head)
    natural = [max(_text_width(r[i], size, "bold" if k == 0 else "normal") for k, r in enumerate(cells))
               for i in range(n)]
    widths = list(natural)
    room = width_pt - gap * (n - 1)
    while sum(widths) > room:
        i = int(np.argmax(widths))
        others = sum(widths) - widths[i]
        widths[i] = max(room - others, room / n)
        if sum(widths) > room:  # still too wide: every column to its share
            widths = [min(w, room / n) for w in widths]
            break
    wrapped = [[_wrap_to(c, widths[i], size, "bold" if k == 0 else "normal") for i, c in enumerate(r)]
               for k, r in enumerate(cells)]
    return widths, gap, wrapped


def _flow(sections):
    """The report as a flow of blocks, in the order the HTML gives them: (kind, payload)."""
    out = []
    for head, items in sections:
        out.append(("head", head))
        for kind, payload in items:
            if kind == "p":
                out.append(("text", payload))
            elif kind == "ul":
                out += [("bullet", x) for x in payload]
            elif kind == "table":
                out.append(("table", payload))
            elif kind == "figures":
                out.append(("figure", payload))
    return out


class _Pages:
    """A4 pages filled top down. A page holds text and at most one figure: the figure is drawn
    on its own canvas, which becomes the page (resized to A4, its axes, texts and legends moved
    into their box), and the page's text is drawn onto it; all in vector, nothing rasterised."""

    def __init__(self, pdf, plt):
        self.pdf, self.plt = pdf, plt
        self.items, self.fig, self.y = [], None, A4[1] - _TOP  # y: inches from the bottom

    def room(self) -> float:
        return self.y - _BOTTOM

    def line(self, text, style, indent=0.0):
        size, weight = _STYLE[style]
        h = size * _LEAD / 72
        if self.room() < h:
            self.flush()
        self.items.append((_MARGIN + indent, self.y, text, size, weight))
        self.y -= h

    def lines(self, text, style, indent=0.0, first="", cont=""):
        size, weight = _STYLE[style]
        width = (A4[0] - 2 * _MARGIN - indent) * 72 - _text_width(first, size, weight)
        for k, s in enumerate(_wrap_to(text, width, size, weight)):
            self.line((first if k == 0 else cont) + s, style, indent)

    def table(self, head, rows):
        size = _STYLE["cell"][0]
        widths, gap, wrapped = table_layout(head, rows, (A4[0] - 2 * _MARGIN) * 72)
        h = size * _LEAD / 72
        for k, row in enumerate(wrapped):
            height = h * max(len(c) for c in row)
            if self.room() < height:
                self.flush()
            x = _MARGIN
            for i, cell in enumerate(row):
                for m, s in enumerate(cell):
                    w = _text_width(s, size, "bold" if k == 0 else "normal")
                    xi = x if i == 0 else x + widths[i] / 72 - w / 72  # numbers to the right
                    self.items.append((xi, self.y - m * h, s, size, "bold" if k == 0 else "normal"))
                x += (widths[i] + gap) / 72
            self.y -= height
        self.y -= h / 2

    def figure_room(self, fig, caption) -> float:
        """The least room (inches) `fig` takes with its caption: 60 % of its height at the
        page's width; less room than that and it starts the next page."""
        w, h = fig.get_size_inches()
        avail_w = A4[0] - 2 * _MARGIN
        return 0.6 * h * min(1.0, avail_w / w) + self._caption_height(caption)

    @staticmethod
    def _caption_height(caption) -> float:
        size = _STYLE["caption"][0]
        return size * _LEAD / 72 * len(_wrap_to(caption, (A4[0] - 2 * _MARGIN) * 72, size)) + 0.1

    def figure(self, fig, caption):
        w, h = fig.get_size_inches()
        avail_w = A4[0] - 2 * _MARGIN
        cap = self._caption_height(caption)
        scale = min(1.0, avail_w / w)
        if self.fig is not None or self.room() < self.figure_room(fig, caption):
            self.flush()
        scale = min(scale, (self.room() - cap) / h)
        bw, bh = w * scale, h * scale
        x0, y0 = (A4[0] - bw) / 2, self.y - bh
        _move_into(fig, (x0 / A4[0], y0 / A4[1], bw / A4[0], bh / A4[1]))
        self.fig = fig
        self.y = y0 - 0.05
        self.lines(caption, "caption")
        self.y -= 0.1

    def flush(self):
        if not self.items and self.fig is None:
            return
        page = self.fig if self.fig is not None else self.plt.figure(figsize=A4)
        for x, y, text, size, weight in self.items:
            page.text(x / A4[0], y / A4[1], text, fontsize=size, weight=weight, family=_FONT, va="top",
                      color="0.25" if size == _STYLE["caption"][0] and weight == "normal" else "k")
        self.pdf.savefig(page)
        if self.fig is None:
            self.plt.close(page)
        self.items, self.fig, self.y = [], None, A4[1] - _TOP


def _move_into(fig, box) -> None:
    """Resize `fig` to an A4 page and move what it holds (axes, figure texts, legends) into `box`
    (x, y, w, h in page fractions), keeping their layout."""
    bx, by, bw, bh = box
    fig.set_size_inches(*A4)
    for ax in fig.axes:
        pos = ax.get_position()
        ax.set_position([bx + pos.x0 * bw, by + pos.y0 * bh, pos.width * bw, pos.height * bh])
    for t in fig.texts:
        x, y = t.get_position()
        t.set_position((bx + x * bw, by + y * bh))
    for leg in fig.legends:
        leg.set_bbox_to_anchor((bx, by, bw, bh), transform=fig.transFigure)


def _pdf(path, title, sub, sections, figs) -> None:
    """A4 portrait pages, the sections in the HTML's order, each figure where its section is
    (a figure too tall for what is left of a page starts the next one), tables set to the
    page's width. Fonts are embedded as TrueType (every glyph the text uses)."""
    from matplotlib.backends.backend_pdf import PdfPages

    plt = _mpl()
    with plt.rc_context({"pdf.fonttype": 42}), \
            PdfPages(path, metadata={"CreationDate": None, "ModDate": None, "Title": title,
                                     "Creator": "auv-replay"}) as pdf:
        pages = _Pages(pdf, plt)
        pages.lines(title, "title")
        pages.lines(sub, "sub")
        flow = _flow(sections)
        for n, (kind, payload) in enumerate(flow):
            if kind == "head":
                nxt = flow[n + 1] if n + 1 < len(flow) else ("text", "")
                need = 1.2 if nxt[0] != "figure" else 0.4 + pages.figure_room(figs[nxt[1]][1], figs[nxt[1]][0])
                if pages.room() < need:  # a heading stays with what follows it
                    pages.flush()
                pages.y -= 0.08
                pages.lines(payload, "head")
            elif kind == "text":
                pages.lines(payload, "text")
            elif kind == "bullet":
                pages.lines(payload, "text", first="• ", cont="   ")
            elif kind == "table":
                pages.table(*payload)
            elif kind == "figure":
                caption, f = figs[payload]
                pages.figure(f, caption)
        pages.flush()


def write_report(path: Path, kind: str, result, prov: Provenance, df=None, fmt: str | None = None,
                 trial=None) -> None:
    """Write the report of `kind` ('replay' or 'calibrate') to `path`, as `fmt` ('.html' or
    '.pdf'; by default the path's suffix); a calibration of a trial of several level pairs
    gives the `trial` too, and gets a section per phase."""
    plt = _mpl()
    if kind == "replay":
        figs = replay_figures(result)
        title, sub, sections = replay_sections(result, prov)
    else:
        figs = calibration_report_figures(result, df, trial)
        title, sub, sections = calibration_sections(result, prov, trial)
    try:
        if (fmt or Path(path).suffix).lower() == ".pdf":
            _pdf(path, title, sub, sections, figs)
        else:
            Path(path).write_text(_html(title, sub, sections, figs), encoding="utf-8")
    finally:
        for _, f in figs:
            plt.close(f)


def write_report_file(report: str, kind: str, result, log_paths, log_result, command: str, trial=None) -> None:
    """The report of a command's run, complete under its name or absent."""
    from .io_util import atomic_path

    prov = provenance(log_paths, log_result.table, log_result.fmt, command)
    with atomic_path(report) as tmp:
        write_report(tmp, kind, result, prov, df=log_result.table, fmt=Path(report).suffix, trial=trial)


SPARSE_CELL = 10  # scenarios: a success-map cell with fewer shows its count, not a share


def levels_figure(rows, rec=None, tested=None, checks=None):
    """Heat maps of Δψ and V_f over (a0, Δa) in viridis (read the same by colour-blind eyes);
    infeasible or unsettled pairs blank. Marked on both: the pairs a trial tested (circles),
    the pairs outside their hull, where every value is the model's extrapolation (hatched),
    the recommended pairs against a current (star: best margin; diamond: smallest a0), the
    pairs that beat the current (outlined), and a --log check that disagrees (a cross)."""
    plt = _mpl()
    a0s = sorted({r["a0"] for r in rows})
    das = sorted({r["da"] for r in rows})
    grids = {q: np.full((len(das), len(a0s)), np.nan) for q in ("delta_psi_deg", "v_f")}
    for r in rows:
        if r["settled"]:
            i, j = das.index(r["da"]), a0s.index(r["a0"])
            grids["delta_psi_deg"][i, j] = r["delta_psi_deg"]
            grids["v_f"][i, j] = 100 * r["v_f"]

    def at(a0, da):  # a pair in the grid's cell coordinates (pairs between cells in between)
        return float(np.interp(a0, a0s, range(len(a0s)))), float(np.interp(da, das, range(len(das))))

    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2))
    handles = {}
    for ax, (q, title, fmt) in zip(axes, (("delta_psi_deg", "Δψ [°]", "{:.0f}"), ("v_f", "V_f [cm/s]", "{:.1f}"))):
        g = grids[q]
        im = ax.imshow(g, origin="lower", aspect="auto", cmap="viridis",
                       extent=(a0s[0] - 0.5, a0s[-1] + 0.5, das[0] - 0.5, das[-1] + 0.5) if len(a0s) == 1 or
                       len(das) == 1 else None)
        ax.set_xticks(range(len(a0s)), [f"{a:g}" for a in a0s])
        ax.set_yticks(range(len(das)), [f"{d:g}" for d in das])
        ax.set_xlabel("a0 [%]")
        ax.set_ylabel("Δa [%]")
        ax.set_title(title)
        ax.grid(False)
        lo, hi = np.nanmin(g), np.nanmax(g)
        for i in range(len(das)):
            for j in range(len(a0s)):
                if np.isfinite(g[i, j]):  # dark text on the light (yellow) end of viridis
                    light = hi > lo and (g[i, j] - lo) / (hi - lo) > 0.55
                    ax.text(j, i, fmt.format(g[i, j]), ha="center", va="center", fontsize=6.5,
                            color="k" if light else "w")
        fig.colorbar(im, ax=ax, shrink=0.85)
        for r in rows:
            if r.get("extrapolated"):
                handles["hatch"] = ax.add_patch(plt.Rectangle(
                    (a0s.index(r["a0"]) - 0.5, das.index(r["da"]) - 0.5), 1, 1, fill=False, ec="0.85", lw=0,
                    hatch="///", label="outside the tested pairs: the model's extrapolation"))
            if rec is not None and r.get("qualifies"):
                handles["beats"] = ax.add_patch(plt.Rectangle(
                    (a0s.index(r["a0"]) - 0.5, das.index(r["da"]) - 0.5), 1, 1, fill=False,
                    ec=_rgb(palette.FAULT), lw=1.2, label=f"V_f beats the current by {100 * rec['margin']:.0f} %"))
        if tested:
            xy = np.array([at(a, d) for a, d in tested])
            ax.scatter(xy[:, 0], xy[:, 1], s=150, facecolors="none", edgecolors="w", linewidths=3.5, zorder=5)
            handles["tested"] = ax.scatter(xy[:, 0], xy[:, 1], s=150, facecolors="none", edgecolors="k",
                                           linewidths=1.5, zorder=6, label="tested (a trial ran there)")
        for c in checks or ():
            if c.get("agrees") is False:
                x, y = at(c["a0"], c["da"])
                handles["disagree"] = ax.scatter([x], [y], marker="X", s=120, color=_rgb(palette.FAULT),
                                                 edgecolors="w", linewidths=0.8, zorder=8,
                                                 label="DISAGREE: model against the trial's calibration")
        for key, marker, label in (("best", "*", "recommended: best margin"),
                                   ("smallest_a0", "D", "recommended: smallest a0")):
            pair = (rec or {}).get(key)
            if pair:
                x, y = at(pair["a0"], pair["da"])
                handles[key] = ax.scatter([x], [y], marker=marker, s=150 if marker == "*" else 70,
                                          color=_rgb(palette.PREDICTED), edgecolors="w", linewidths=0.9, zorder=7,
                                          label=label)
    if rec is not None:
        fig.suptitle(f"against a current of {100 * rec['current']:.1f} cm/s", fontsize=9)
    if handles:
        fig.legend(handles=list(handles.values()), loc="lower center", ncol=min(3, len(handles)), fontsize=8,
                   frameon=False)
    fig.tight_layout(rect=(0, 0.1 if handles else 0, 1, 1))
    return fig


SWEEP_LABELS = {"current_speed": "current speed [m/s]", "current_dir_deg": "current direction [° from North]",
                "dpsi_error_deg": "error of the onboard Δψ̂ [°]", "start_distance": "start distance [m]",
                "start_bearing_deg": "start bearing from the target [°]",
                "start_heading_deg": "start heading [° from North]"}


def success_map(table, x: str, y: str, v_f: float | None = None, bins: int | None = None):
    """The share of scenarios that got home, binned over two inputs, in cividis (0 % and 100 %
    told apart by any eye, and in grey print); each cell carries its count of scenarios, and a
    cell of fewer than 10 is greyed and its share left unprinted, so an edge cell of one
    scenario does not read as a solid 0 or 1. Unless `bins` is given, the grid is as fine as
    about 20 scenarios a cell allow, from 4 x 4 to 16 x 16."""
    plt = _mpl()
    if bins is None:
        bins = int(min(16, max(4, math.isqrt(len(table) // 20))))
    xs, ys = table[x].to_numpy(float), table[y].to_numpy(float)
    ok = table.success.to_numpy(bool)
    xe = np.linspace(xs.min(), xs.max() + 1e-12, bins + 1)
    ye = np.linspace(ys.min(), ys.max() + 1e-12, bins + 1) if np.ptp(ys) > 0 else np.array([ys.min() - 0.5, ys.max() + 0.5])
    tot, _, _ = np.histogram2d(xs, ys, [xe, ye])
    good, _, _ = np.histogram2d(xs[ok], ys[ok], [xe, ye])
    share = np.where(tot >= SPARSE_CELL, good / np.maximum(tot, 1), np.nan)
    fig, ax = plt.subplots(figsize=(8, 6))
    scale = 1 / v_f if v_f else 1.0
    ax.set_facecolor("0.85")  # a cell of too few scenarios
    im = ax.pcolormesh(xe * scale, ye, share.T, cmap="cividis", vmin=0, vmax=1, shading="flat")
    fig.colorbar(im, ax=ax, label="share that got home")
    cx, cy = (xe[:-1] + xe[1:]) / 2 * scale, (ye[:-1] + ye[1:]) / 2
    size = 6 if bins <= 16 else 4.5
    for i in range(len(cx)):
        for j in range(len(cy)):
            n = int(tot[i, j])
            if n == 0:
                continue
            text = f"{share[i, j]:.0%}\n{n}" if n >= SPARSE_CELL else f"n={n}"
            dark = n < SPARSE_CELL or share[i, j] > 0.6  # cividis is light (yellow) at 1
            ax.text(cx[i], cy[j], text, ha="center", va="center", fontsize=size, color="k" if dark else "w")
    xl = SWEEP_LABELS.get(x, x)
    ax.set_xlabel(f"{xl.split(' [')[0]} / V_f (V_f = {100 * v_f:.1f} cm/s)" if v_f else xl)
    ax.set_ylabel(SWEEP_LABELS.get(y, y))
    ax.set_title(f"{len(table):,} scenarios: share that got home (top), scenarios in the cell (below); "
                 f"grey: fewer than {SPARSE_CELL}", fontsize=9)
    ax.grid(False)
    fig.tight_layout()
    return fig
