"""The figures of the reports and of `levels --plot` and `sweep --plot`, drawn with matplotlib
(Agg): the replay's map and series, the calibration's spiral and drift, the levels maps and the
sweep's success map. Colours from `palette`."""
from __future__ import annotations

import math

import numpy as np

from . import palette
from .render import SMOOTH_S, compass_deg, moving_average, pre_fault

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


def _current_arrow(ax, n, e, x0=0.9):
    """The current as an arrow in an upper corner of the axes (the right one unless `x0` says
    otherwise), with its value in words."""
    sp = math.hypot(n, e)
    if sp <= 0:
        return
    ax.annotate("", xy=(x0 + 0.08 * e / sp, 0.88 + 0.08 * n / sp), xytext=(x0, 0.88), xycoords="axes fraction",
                arrowprops={"arrowstyle": "-|>", "color": _rgb(palette.CURRENT), "lw": 2})
    ax.text(x0, 0.78, f"current\n{100 * sp:.1f} cm/s\ntoward {math.degrees(math.atan2(e, n)) % 360:.0f}°",
            transform=ax.transAxes, ha="center", va="top", fontsize=8, color="0.25")


_ZORDER = {0: 5, 1: 6}  # the logged run (thick) under the predicted one (thin): both seen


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
                    zorder=_ZORDER.get(k, 3))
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
        a1.plot(*_thin(t, d), color=_rgb(run.color), lw=lw, label=label, zorder=_ZORDER.get(k, 3))
        w = t <= head_to
        a2.plot(t[w], _wrapped_line(compass_deg(tab.psi.to_numpy(float)[w])), color=_rgb(run.color), lw=lw,
                zorder=_ZORDER.get(k, 3))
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
        # the corner away from the switching axis's arrow, which starts at the first centroid
        first_right = cy[0] > np.nanmedian(y[inwin])
        _current_arrow(ax, cur.n, cur.e, x0=0.1 if first_right else 0.9)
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
