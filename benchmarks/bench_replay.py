"""`auv-replay replay` speed (issue 5): a 30-minute, 20 Hz incident end to end, stage by stage,
and rendering 1,000,000 samples to Rerun.

    python benchmarks/bench_replay.py
"""
from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd


def main() -> None:
    from replay.logs import read_log
    from replay.pipeline import replay
    from replay.render import close_recording, open_recording, render
    from replay.simulate_out import write_simulation
    from sim import MEDUSA, HomingLaw, Mission, NominalLaw, simulate
    from sim.sensors import SensorConfig

    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "incident.mcap"
        law = Mission(NominalLaw(a_surge=50, waypoint=(0.0, 0.0)), 60.0, HomingLaw(66, 33, math.radians(-90), (0.0, 0.0)))
        traj = simulate(MEDUSA, law, start=(-60.0, 40.0, 0.0), duration=1800.0, current=(0.0, 0.02), output_rate=40.0)
        traj.attrs["scenario"]["target"] = [0.0, 0.0]
        write_simulation(traj, log, sensors=SensorConfig(gps_rate=10.0, compass_rate=20.0, command_rate=20.0), seed=1)
        read_log(log)  # warm the compiled kernels, as a second run would find them cached
        stages = {}
        t0 = time.perf_counter()
        df = read_log(log)
        stages["ingest"] = time.perf_counter() - t0
        marks = {}
        t1 = time.perf_counter()

        def progress(msg):
            marks[msg.split(":")[0][:24]] = time.perf_counter() - t1

        res = replay(df, target_ned=(0.0, 0.0), progress=progress)
        total_pipeline = time.perf_counter() - t1
        keys = list(marks)
        fit_start = marks[keys[1]] if len(keys) > 1 else 0.0
        sim_start = marks[keys[2]] if len(keys) > 2 else total_pipeline
        stages["fit (and controller inference)"] = sim_start - fit_start + fit_start
        stages["simulate + compare"] = total_pipeline - sim_start
        t2 = time.perf_counter()
        rec = open_recording("bench", str(Path(d) / "out.rrd"), False, None, res)
        render(res, rec)
        close_recording(rec)
        stages["render"] = time.perf_counter() - t2
        total = sum(stages.values())
        print(f"replay of {len(df):,} rows (30 min at 20 Hz):")
        for k, v in stages.items():
            print(f"  {k:<32} {v:6.2f} s")
        print(f"  {'total':<32} {total:6.2f} s   (target < 15 s)")

        # Rendering 1,000,000 samples: columnar against the same points in a per-row loop (on 10k).
        import rerun as rr

        n = 1_000_000
        t = np.arange(n) * 0.05
        xy = np.column_stack([np.cos(t / 20) * t / 100, np.sin(t / 20) * t / 100])
        rec = rr.RecordingStream("bench-1m")
        rec.save(str(Path(d) / "big.rrd"))
        t3 = time.perf_counter()
        rec.send_columns("map/v", indexes=[rr.TimeColumn("since_fault", duration=t)], columns=rr.Points2D.columns(positions=xy))
        rec.send_columns("series/d", indexes=[rr.TimeColumn("since_fault", duration=t)],
                         columns=rr.Scalars.columns(scalars=np.hypot(xy[:, 0], xy[:, 1])))
        rec.flush()
        t_cols = time.perf_counter() - t3
        m = 10_000
        t4 = time.perf_counter()
        for i in range(m):
            rec.set_time("since_fault", duration=float(t[i]))
            rec.log("map/w", rr.Points2D([xy[i]]))
        rec.flush()
        t_loop = (time.perf_counter() - t4) * n / m
        rec.disconnect()
        print(f"rendering {n:,} samples (positions and a scalar): {t_cols:.2f} s columnar (target < 2 s); "
              f"a per-row loop would take ~{t_loop:.0f} s: {t_loop / t_cols:.0f}x")


if __name__ == "__main__":
    _ = pd
    main()
