"""Reports to attach to a ticket: one self-contained HTML file (figures inline as SVG, styles
inline, no script and no external request) or a PDF, for a replayed incident or a
calibration trial. The figures are `figures`' and the PDF's layout is `pdf`'s.

Same input, same output: no wall-clock time is written (the log's own UTC span is), SVG ids
are salted with a constant and the PDF carries no creation date.
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .figures import _mpl, calibration_figures, replay_figures
from .pdf import _pdf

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


# ---------------------------------------------------------------- documents

CSS = """body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,'DejaVu Sans',sans-serif;max-width:60rem;
margin:2rem auto;padding:0 1rem;color:#1b1b1b;line-height:1.45}h1{font-size:1.5rem;margin-bottom:.2rem}
h2{font-size:1.15rem;border-bottom:1px solid #ccc;padding-bottom:.2rem;margin-top:2rem}
.sub{color:#555;margin-top:0}table{border-collapse:collapse;margin:.5rem 0;font-variant-numeric:tabular-nums}
th,td{border-bottom:1px solid #ddd;padding:.25rem .7rem;text-align:right}th:first-child,td:first-child{text-align:left}
thead th{background:#f3f3f3}figure{margin:1rem 0}figure svg{width:100%;height:auto}figcaption{color:#555;font-size:.9rem}
td{white-space:nowrap}td.long{white-space:normal;word-break:break-all}td.text{white-space:normal}.key{font-size:1.3rem;font-weight:600}.warn{color:#8a4b00}code{font-size:.9em;word-break:break-all}
@media print{body{margin:0;max-width:none}figure{break-inside:avoid}}"""


def _svg(fig) -> str:
    buf = io.StringIO()
    fig.savefig(buf, format="svg", metadata={"Date": None, "Creator": None})
    s = buf.getvalue()
    return s[s.index("<svg"):]


def _td(cell) -> str:
    """A table cell: numbers keep to one line; long unbroken text (a path, a SHA-256) breaks
    anywhere; a phrase wraps at its spaces."""
    text = str(cell)
    if max((len(w) for w in text.split()), default=0) > 24:
        return f'<td class="long">{_esc(text)}</td>'
    if " " in text.strip() and len(text) > 30:
        return f'<td class="text">{_esc(text)}</td>'
    return f"<td>{_esc(text)}</td>"


def _table(head, rows) -> str:
    h = "".join(f"<th>{_esc(str(c))}</th>" for c in head)
    b = "".join("<tr>" + "".join(_td(c) for c in r) + "</tr>" for r in rows)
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
        [f"switches to {res.radius_m:g} m"] + ["never" if x.switches_to_radius is None else f"{x.switches_to_radius}"
                                               for x in m],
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
        return head + ["not calibrated (its section says why)", "", "", ""]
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
            what = f"constant a_p = {p.levels[0]:g}: circles, for the current" if p.kind == "constant" \
                else "no switching law (idle, manual or transit)"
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
