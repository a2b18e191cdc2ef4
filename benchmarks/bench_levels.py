"""`levels` speed (issue 15): a 13 x 7 table (a0 30:90:5, Δa 10:40:5, the feasible pairs) with
200 uncertainty draws per pair, all limit cycles in parallel batches, against the same limit
cycles one at a time with sim.limit_cycle (timed on a sample of them and scaled), in the
same run.

    python benchmarks/bench_levels.py [--samples 200]
"""
from __future__ import annotations

import argparse
import time

from estimators import levels as lv
from sim import MEDUSA, limit_cycle


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=200)
    args = ap.parse_args()
    grid, skipped = lv.pairs([30 + 5 * k for k in range(13)], [10 + 5 * k for k in range(7)])
    stderr = {k: abs(v) * 0.05 for k, v in MEDUSA.to_dict().items()}
    lv.table(MEDUSA, grid[:2], stderr, 4)  # compile once
    t0 = time.perf_counter()
    rows = lv.table(MEDUSA, grid, stderr, args.samples, seed=1)
    t_batch = time.perf_counter() - t0
    n = len(grid) * (args.samples + 1)
    draws = lv.draw_params(MEDUSA, stderr, 6, seed=2)
    sample = [(p, a0, da) for (a0, da) in grid[:: max(1, len(grid) // 10)] for p in draws[:2]]
    t0 = time.perf_counter()
    for p, a0, da in sample:
        try:
            limit_cycle(p, a0, da, controller_rate=10.0, min_cycles=20)
        except (ArithmeticError, ValueError):
            pass
    t_one = (time.perf_counter() - t0) / len(sample)
    settled = sum(r["settled"] for r in rows)
    print(f"{len(grid)} feasible pairs of 13 x 7 ({len(skipped)} skipped), {args.samples} draws each: {n:,} limit "
          f"cycles in {t_batch:.1f} s (goal < 30 s); one at a time {t_one * 1e3:.1f} ms each, {t_one * n:.0f} s for all: "
          f"{t_one * n / t_batch:.1f}x; {settled} pairs settled")


if __name__ == "__main__":
    main()
