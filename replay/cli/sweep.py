"""`auv-replay sweep`: a Monte Carlo of the homing on Dask: how likely is the vehicle to get
home, and how long will it take?"""
from __future__ import annotations

import math
import time
from pathlib import Path

import click

from ..errors import BadInputError
from ..io_util import check_output
from .common import (check_scheduler, controller_rate as parse_rate, emit_json, every_2s, is_quiet,
                     progress_printer)
from .help import Num, command, option
from .options import (CONTROLLER, OUTPUT, PLOT_FORMATS, cluster_options, controller_rate_option, json_option,
                      model_choice, model_options, param_sd_option, plot_option, seed_option, stack, verbosity)

SCENARIOS = "Scenarios (each drawn uniformly from LO:HI)"
BLOCK_BUDGET = 2 * 2**30  # bytes one block of a sweep may hold
TABLE_BUDGET = 2 * 2**30  # bytes the whole table may hold in this process
ROW_BYTES = 300  # a scenario's row: ~100 B in the frame, three times that while it is joined and written
SIM_RATE = 1.3e6  # simulated seconds a second on this 2-core machine (benchmarks/bench_sim.py: 1.2-1.6 M)
MAX_SIMULATED = 1e9  # scenarios x duration: about 13 minutes here
INPUTS = ("current_speed", "current_dir_deg", "dpsi_error_deg", "start_distance", "start_bearing_deg",
          "start_heading_deg")
EXAMPLES = (
    ("10,000 homings of Table 2's MEDUSA against currents up to 6 cm/s, with a success map:",
     "auv-replay sweep --vehicle medusa --current-speed 0:0.06 --n 10000 -o sweep.parquet --plot map.png"),
    ("A fitted model with its covariance, an onboard Δψ̂ off by 3° (sd), on a lab cluster:",
     "auv-replay sweep --model model.json --dpsi-error-sd 3 --scheduler tls://10.0.0.5:8786 -o sweep.parquet"),
)


def _options(f):
    return stack(
        model_options("Vehicle model JSON written by `fit -o` (with its covariance)."), param_sd_option,
        option("--a0", type=Num(0, 100, unit="%"), default=66.0, show_default=True, section=CONTROLLER,
               help="Mean port command [%]."),
        option("--da", type=Num(0, 100, unit="%"), default=33.0, show_default=True, section=CONTROLLER,
               help="Switching amplitude [%]."),
        option("--dpsi", type=Num(-360, 360, unit="deg"), default=None, section=CONTROLLER,
               help="Onboard offset estimate Δψ̂ [deg] [default: the model's Δψ at a0, Δa]."),
        controller_rate_option,
        option("--current-speed", default="0", show_default=True, metavar="LO:HI", section=SCENARIOS,
               help="Current speed [m/s]."),
        option("--current-dir", default="0:360", show_default=True, metavar="LO:HI", section=SCENARIOS,
               help="Current direction [deg, toward]."),
        option("--dpsi-error-sd", type=Num(0, 90, unit="deg"), default=0.0, show_default=True, section=SCENARIOS,
               help="Error of the onboard Δψ̂ [deg], normal."),
        option("--start-distance", default="100", show_default=True, metavar="LO:HI", section=SCENARIOS,
               help="Start distance from the target [m]."),
        option("--start-heading", default="0:360", show_default=True, metavar="LO:HI", section=SCENARIOS,
               help="Start heading [deg]."),
        option("--start-bearing", default="0:360", show_default=True, metavar="LO:HI", section=SCENARIOS,
               help="Where the vehicle starts, seen from the target [deg from North, clockwise]: one value "
                    "reproduces an incident's geometry."),
        option("--n", "n_scenarios", type=Num(1, 1e8, integer=True), default=10000, show_default=True,
               section=SCENARIOS, help="Scenarios."),
        option("--duration", type=Num(1, 1e6, unit="s"), default=2000.0, show_default=True, section=SCENARIOS,
               help="Seconds simulated each [s]."),
        option("--radius", type=Num(0, 1e5, open_lo=True, unit="m"), default=10.0, show_default=True,
               section=SCENARIOS, help="Arrival radius about the target [m]."),
        option("--deadline", type=Num(0, 1e6, unit="s"), default=None, section=SCENARIOS,
               help="Home by then [s] [default: the duration]."),
        seed_option("the scenarios: the same table on any number of workers"),
        option("--block", type=Num(1, 100000, integer=True), default=500, show_default=True, section="Cluster (Dask)",
               help="Scenarios per Dask task."),
        option("--max-simulated", "max_simulated", type=Num(1, 1e15, unit="s"), default=MAX_SIMULATED,
               show_default=True, section=SCENARIOS,
               help="Most simulated seconds (--n x --duration) to run; more is refused before any work, with the "
                    "estimate [s]."),
        cluster_options,
        option("-o", "--output", required=True, type=click.Path(dir_okay=False), metavar="OUT.parquet",
               section=OUTPUT, help="One row per scenario."),
        plot_option("a success map over --map-x and --map-y"),
        option("--map-x", default="current_speed", show_default=True, type=click.Choice(INPUTS), section=OUTPUT,
               help="The success map's x input."),
        option("--map-y", default="dpsi_error_deg", show_default=True, type=click.Choice(INPUTS), section=OUTPUT,
               help="The success map's y input."),
        json_option, verbosity,
    )(f)


def value_range(text: str | None, option: str, scale: float = 1.0) -> tuple[float, float]:
    """'LO:HI' or a single value, times `scale`."""
    try:
        parts = [float(x) for x in str(text).split(":")]
        if len(parts) not in (1, 2) or not all(math.isfinite(v) for v in parts):
            raise ValueError
    except ValueError:
        raise BadInputError(f"{option} {text!r}: expected LO:HI or one value") from None
    lo, hi = (parts[0], parts[-1])
    if hi < lo:
        raise BadInputError(f"{option} {text!r}: HI below LO")
    return lo * scale, hi * scale


def check_budget(n: int, duration: float, max_simulated: float) -> None:
    """A sweep whose table would not fit this process, or whose work is beyond the budget,
    is refused before any work, with the estimate."""
    table = n * ROW_BYTES
    if table > TABLE_BUDGET:
        raise BadInputError(f"--n {n:,}: the table would hold about {table / 2**30:.1f} GiB here ({ROW_BYTES} B a "
                            f"scenario), beyond {TABLE_BUDGET / 2**30:.0f} GiB; run it as several sweeps of --n "
                            f"{TABLE_BUDGET // ROW_BYTES:,} or less, each with its own --seed")
    work = n * duration
    if work > max_simulated:
        raise BadInputError(f"--n {n:,} x --duration {duration:g} s is {work:.3g} simulated seconds, about "
                            f"{work / SIM_RATE / 3600:,.1f} h on this machine's two cores (~{SIM_RATE / 1e6:.1f} M a "
                            f"second); the budget is {max_simulated:.3g}: lower --n or --duration, or raise "
                            "--max-simulated (more workers on a cluster divide the time)")


def check_blocks(duration: float, n: int, block: int) -> list[int]:
    """The block sizes; a block that no worker holds is refused before any work."""
    from sim.montecarlo import block_bytes, largest_block

    b = min(block, n)
    need = block_bytes(duration, b)
    if need > BLOCK_BUDGET:
        raise BadInputError(f"--duration {duration:g} s with --block {b}: a block's runs would hold about "
                            f"{need / 2**30:.1f} GiB ({b} scenarios × {duration + 1:,.0f} samples), beyond the "
                            f"{BLOCK_BUDGET / 2**30:.0f} GiB a worker is given; lower --block to "
                            f"{largest_block(duration, BLOCK_BUDGET)} or less, or --duration")
    return [min(block, n - k) for k in range(0, n, block)]


def make_spec(o, params, rate, spec_name):
    """The sweep's inputs, and the model's limit cycle at (a0, Δa)."""
    from sim import limit_cycle
    from sim.montecarlo import SweepSpec

    from ..model_file import model_uncertainty

    a0, da = o["a0"], o["da"]
    if not a0 - da > 0 or a0 + da > 100:
        raise BadInputError(f"--a0 {a0:g} --da {da:g}: the law needs a0 - Δa > 0 and a0 + Δa <= 100")
    log_cov = model_uncertainty(spec_name, "--model")[1] if o["param_sd"] is None else None
    try:
        lc = limit_cycle(params, a0, da, controller_rate=rate)
    except (ArithmeticError, ValueError) as exc:
        raise BadInputError(f"--a0 {a0:g} --da {da:g}: the model has no limit cycle there ({exc})") from None
    deg = math.pi / 180
    spec = SweepSpec(params, a0, da, math.radians(o["dpsi"]) if o["dpsi"] is not None else lc.delta_psi,
                     current_speed=value_range(o["current_speed"], "--current-speed"),
                     current_dir=value_range(o["current_dir"], "--current-dir", deg),
                     dpsi_error_sd=math.radians(o["dpsi_error_sd"]),
                     start_distance=value_range(o["start_distance"], "--start-distance"),
                     start_heading=value_range(o["start_heading"], "--start-heading", deg),
                     start_bearing=value_range(o["start_bearing"], "--start-bearing", deg),
                     duration=float(o["duration"]), radius=float(o["radius"]), deadline=o["deadline"],
                     controller_rate=rate, log_cov=log_cov, param_sd=float(o["param_sd"] or 0.0))
    return spec, lc


def block_progress(sizes: list[int]):
    """`done(k, n)` for the blocks: a line on stderr at most every 2 s (and the last), with
    the scenarios done, their rate and the time left; silent under -q."""
    progress = progress_printer("sweep: ")

    def say(k, n, el):
        m = sum(sizes[:k]) if k < n else sum(sizes)  # the blocks are of one size but the last
        rate = m / el if el > 0 else 0.0
        left = f", about {(sum(sizes) - m) / rate:.0f} s left" if k < n and rate > 0 else ""
        progress(f"{k}/{n} blocks, {m:,} of {sum(sizes):,} scenarios, {rate:,.0f}/s{left}")

    return every_2s(say)


def run_blocks(spec, seed: int, sizes: list[int], scheduler, workers) -> list:
    from sim.montecarlo import run_block

    done = block_progress(sizes)
    if scheduler == "synchronous":
        out = []
        for i, m in enumerate(sizes):
            out.append(run_block(spec, seed, i, m))
            done(i + 1, len(sizes))
        return out
    from ..cluster import map_on_cluster

    quiet = is_quiet()

    def announce(n_workers, link):
        if not quiet:
            click.echo(f"auv-replay: sweep: {sum(sizes):,} scenarios in {len(sizes)} blocks on {n_workers} worker(s)"
                       + (f"; dashboard {link}" if link else ""), err=True)

    return map_on_cluster(run_block, spec, ([seed] * len(sizes), list(range(len(sizes))), sizes), scheduler,
                          int(workers) if workers else None, announce, done)


def summary_lines(summ, o, lc, spec, n, wall, out) -> list[str]:
    lo, hi = summ["p_success_ci"]
    q, fq = summ["time_to_radius_quantiles_s"], summ["final_radius_quantiles_m"]
    radius, duration = o["radius"], o["duration"]
    lines = [f"{n:,} scenarios of {duration:g} s (model's V_f {100 * lc.v_f:.2f} cm/s, Δψ {math.degrees(lc.delta_psi):.2f}°; "
             f"onboard Δψ̂ {math.degrees(spec.dpsi):.2f}°) in {wall:.1f} s",
             f"P(home: within {radius:g} m by {o['deadline'] or duration:g} s, and staying) = {summ['p_success']:.3f} "
             f"(95 % CI {lo:.3f} … {hi:.3f})"]
    if q:
        lines.append(f"time to {radius:g} m, of the {summ['time_to_radius_n']:,} of {n:,} that got there: "
                     f"5 % {q['0.05']:.0f} s, median {q['0.5']:.0f} s, 95 % {q['0.95']:.0f} s")
    lines.append(f"final orbit radius: median {fq['0.5']:.1f} m, 95 % {fq['0.95']:.1f} m")
    model_dpsi = math.degrees(lc.delta_psi)
    for w in summ["worst"][:3]:
        loaded = math.degrees(spec.dpsi) + w["dpsi_error_deg"]  # what that run's controller held
        off = (loaded - model_dpsi + 180.0) % 360.0 - 180.0
        lines.append(f"worst: block {w['block']} scenario {w['scenario']}: current {100 * w['current_speed']:.1f} cm/s "
                     f"toward {w['current_dir_deg']:.0f}°, Δψ̂ {loaded:.1f}° ({off:+.1f}° from the model's Δψ), "
                     f"started {w['start_distance']:.0f} m away, {w['distance_at_end_m']:.0f} m away at the end")
    from estimators.levels import too_few_segments

    short = too_few_segments(spec.log_cov)
    if short:
        lines.append(f"note: the model's covariance came from {short[0]} segments for {short[1]} unknowns: its "
                     "parameter draws vary too few directions, so the spread above understates the model's part")
    return lines + [f"wrote {out}" + (f" and {o['plot']}" if o["plot"] else "")]


def register(group):
    @command(group, examples=EXAMPLES)
    @_options
    def sweep(**o):
        """Monte Carlo of the homing: how likely is the vehicle to get home, and how long will it take?"""
        run(o)

    return sweep


def run(o) -> None:
    import pandas as pd
    from sim.montecarlo import summary

    from ..io_util import atomic_path
    from ..model_file import load_model

    spec_name, opt = model_choice(o["model_file"], o["vehicle_name"], "sweep")
    params, _ = load_model(spec_name, opt)
    out, _ = check_output(o["output"], (".parquet",), "-o")
    if o["plot"]:
        check_output(o["plot"], PLOT_FORMATS, "--plot")
    check_scheduler(o["scheduler"])
    rate = parse_rate(o["controller_rate"])
    spec, lc = make_spec(o, params, rate, spec_name)
    n = int(o["n_scenarios"])
    check_budget(n, float(o["duration"]), float(o["max_simulated"]))
    sizes = check_blocks(float(o["duration"]), n, int(o["block"]))
    t0 = time.perf_counter()
    table = pd.concat(run_blocks(spec, int(o["seed"]), sizes, o["scheduler"], o["workers"]), ignore_index=True)
    wall = time.perf_counter() - t0
    with atomic_path(out) as tmp:
        table.to_parquet(tmp, index=False)
    summ = summary(table)
    summ.update({"v_f": lc.v_f, "delta_psi_deg": math.degrees(lc.delta_psi), "onboard_dpsi_deg": math.degrees(spec.dpsi),
                 "wall_s": wall, "simulated_s_per_s": n * float(o["duration"]) / wall if wall > 0 else None})
    if o["plot"]:
        from ..figures import success_map

        fig = success_map(table, o["map_x"], o["map_y"], lc.v_f if o["map_x"] == "current_speed" else None)
        with atomic_path(o["plot"]) as tmp:
            fig.savefig(tmp, format=Path(o["plot"]).suffix[1:])
    if o["as_json"]:
        emit_json(summ)
        return
    click.echo("\n".join(summary_lines(summ, o, lc, spec, n, wall, out)))
