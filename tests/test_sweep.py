"""`auv-replay sweep`: the Monte Carlo of the homing on Dask, checked against the paper's
Example 5 (a current along East, start (-20, 20), heading 0, MEDUSA at a0 = 66, Δa = 33 with
its own Δψ): currents of 0.1-0.7 V_f reach the target's neighbourhood, V_c = V_f does not."""
import functools
import json

import numpy as np
import pandas as pd
import pytest

from sim import MEDUSA, limit_cycle
from tests.conftest import run_cli



@functools.cache
def v_f() -> float:
    """MEDUSA's V_f at a0 = 66, Δa = 33, from its limit cycle: computed when a test needs it,
    not at collection (where each of pytest's workers compiled the simulator at once)."""
    return limit_cycle(MEDUSA, 66, 33).v_f

EXAMPLE5 = ["--vehicle", "medusa", "--a0", "66", "--da", "33", "--current-dir", "90", "--start-distance", "28.28",
            "--start-heading", "0", "--duration", "3000", "--radius", "10"]


@pytest.mark.slow
def test_the_sweep_reproduces_example_5_and_finds_the_boundary_near_v_f(tmp_path):
    out = tmp_path / "sweep.parquet"
    res = run_cli("sweep", *EXAMPLE5, "--current-speed", f"0:{1.3 * v_f()}", "--n", "800", "--block", "200",
                  "--workers", "2", "-o", out, "--json", "--plot", tmp_path / "map.png", "--map-y", "start_bearing_deg")
    assert res.returncode == 0, res.stderr
    assert "sweep: 4/4 blocks, 800 of 800 scenarios" in res.stderr  # the progress line, at least the last
    summ = json.loads(res.stdout)
    t = pd.read_parquet(out)
    assert len(t) == 800 and summ["n"] == 800
    # the time quantiles are of the runs that got there, and say how many those are
    assert summ["time_to_radius_n"] == int(t.time_to_radius_s.notna().sum()) < 800
    ratio = t.current_speed / v_f()
    for lo, hi in ((0.05, 0.15), (0.35, 0.45), (0.65, 0.75)):  # 0.1, 0.4 and 0.7 V_f: home, every one
        assert t[(ratio > lo) & (ratio < hi)].success.all()
    assert t[(ratio > 0.98) & (ratio < 1.1)].success.mean() < 0.5  # V_c = V_f: not home
    edges = np.arange(0.0, 1.3001, 0.05)
    share = [t[(ratio >= a) & (ratio < b)].success.mean() for a, b in zip(edges[:-1], edges[1:])]
    boundary = edges[int(np.argmax(np.array(share) < 0.5))]
    assert 0.8 <= boundary <= 1.05, (boundary, share)
    lo, hi = summ["p_success_ci"]
    assert lo <= summ["p_success"] <= hi and summ["successes"] == int(t.success.sum())
    assert (tmp_path / "map.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_the_same_seed_gives_the_same_table_on_any_number_of_workers(tmp_path):
    args = [*EXAMPLE5, "--current-speed", f"0:{v_f()}", "--dpsi-error-sd", "10", "--n", "300", "--block", "70",
            "--seed", "7", "--param-sd", "0.05"]
    tables = []
    for i, engine in enumerate((["--scheduler", "synchronous"], ["--workers", "1"], ["--workers", "2"])):
        out = tmp_path / f"s{i}.parquet"
        res = run_cli("sweep", *args, *engine, "-o", out)
        assert res.returncode == 0, res.stderr
        tables.append(pd.read_parquet(out))
    for t in tables[1:]:
        pd.testing.assert_frame_equal(t, tables[0], check_exact=True)
    arrived = int(tables[0].time_to_radius_s.notna().sum())
    assert f"time to 10 m, of the {arrived:,} of 300 that got there:" in res.stdout, res.stdout
    other = tmp_path / "other.parquet"
    run_cli("sweep", *args[:-4], "--seed", "8", "--param-sd", "0.05", "--scheduler", "synchronous", "-o", other)
    assert not pd.read_parquet(other).current_speed.equals(tables[0].current_speed)


def test_bad_sweep_input_is_one_line(tmp_path):
    for args, msg in ((["--vehicle", "medusa", "-o", tmp_path / "x.csv"], ".parquet"),
                      (["--vehicle", "medusa", "--current-speed", "0.1:0.05", "-o", tmp_path / "x.parquet"], "HI below"),
                      (["--vehicle", "medusa", "--map-x", "nope", "-o", tmp_path / "x.parquet"], "'nope' is not one of"),
                      (["-o", tmp_path / "x.parquet"], "--model")):
        res = run_cli("sweep", *args)
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and msg in res.stderr, res.stderr
    assert not list(tmp_path.iterdir())


def test_the_worst_cases_give_the_onboard_error_against_the_model(tmp_path):
    """Before: "Δψ̂ error +0.0°" with --dpsi 5° off the model (only the drawn part was shown)."""
    import math

    model = math.degrees(limit_cycle(MEDUSA, 66, 33, controller_rate=10.0).delta_psi)
    res = run_cli("sweep", "--vehicle", "medusa", "--a0", "66", "--da", "33", "--dpsi", f"{model + 5:.4f}", "--n", "20",
                  "--duration", "300", "--scheduler", "synchronous", "-o", tmp_path / "w.parquet")
    assert res.returncode == 0, res.stderr
    worst = [ln for ln in res.stdout.splitlines() if ln.startswith("worst:")]
    assert worst and all("(+5.0° from the model's Δψ)" in ln and "started" in ln for ln in worst), res.stdout


def test_a_start_bearing_places_every_run_where_the_incident_began(tmp_path):
    """--start-bearing 135 --start-distance 50: every run starts 50 m South-East of the target
    (N -35.4, E 35.4), as an incident did; the default still draws the bearing as before."""
    out = tmp_path / "b.parquet"
    res = run_cli("sweep", "--vehicle", "medusa", "--start-bearing", "135", "--start-distance", "50", "--n", "10",
                  "--duration", "200", "--scheduler", "synchronous", "-o", out)
    assert res.returncode == 0, res.stderr
    t = pd.read_parquet(out)
    assert np.allclose(t.start_bearing_deg, 135.0) and np.allclose(t.start_distance, 50.0)
    free = tmp_path / "f.parquet"
    assert run_cli("sweep", "--vehicle", "medusa", "--n", "10", "--duration", "200", "--scheduler", "synchronous",
                   "-o", free).returncode == 0
    assert pd.read_parquet(free).start_bearing_deg.nunique() == 10


def _map(n, seed=0):
    from replay.figures import success_map

    rng = np.random.default_rng(seed)
    speed = rng.uniform(0.0, 0.1, n)
    speed[:2] = 0.0, 0.1  # the bins' edges are the ends of the range: 0.05 is an edge
    t = pd.DataFrame({"current_speed": speed, "start_bearing_deg": rng.uniform(0, 360, n), "success": speed < 0.05})
    return success_map(t, "current_speed", "start_bearing_deg", v_f=0.1), t


def test_the_success_map_is_colour_blind_safe_and_counts_its_cells():
    """Before: RdYlGn (0 % and 100 % the same olive under deuteranopia), no counts, raw column
    names on the axes, and a 16 x 16 grid whatever the number of scenarios."""
    import matplotlib.pyplot as plt

    fig, t = _map(400)
    ax = fig.axes[0]
    (mesh,) = ax.collections
    assert mesh.get_cmap().name == "cividis"
    share = np.ma.filled(mesh.get_array(), np.nan).reshape(4, 4)  # 400 scenarios: 4 x 4, ~25 a cell
    # success is speed < 0.05 = half the range: the left two columns all home, the right two none
    assert np.all(share[:, :2] == 1.0) and np.all(share[:, 2:] == 0.0)
    counts = [int(x.get_text().split("\n")[1]) for x in ax.texts]
    assert sum(counts) == len(t)
    assert ax.get_xlabel().startswith("current speed / V_f") and ax.get_ylabel() == "start bearing from the target [°]"
    plt.close(fig)


def test_a_cell_of_few_scenarios_shows_its_count_not_a_share():
    import matplotlib.pyplot as plt

    fig, t = _map(30)  # 4 x 4 cells of about 2
    ax = fig.axes[0]
    (mesh,) = ax.collections
    assert np.ma.getmaskarray(mesh.get_array()).all() or np.isnan(np.ma.filled(mesh.get_array(), np.nan)).all()
    assert all(x.get_text().startswith("n=") for x in ax.texts)
    assert sum(int(x.get_text()[2:]) for x in ax.texts) == len(t)
    plt.close(fig)
