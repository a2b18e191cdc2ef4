"""`auv-replay simulate`: output file, option errors and exit codes, through the console entry
point (in this process, as conftest.run_cli does; `--version` in a process of its own)."""
import math
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from tests.conftest import run_cli


def test_version():
    res = subprocess.run([sys.executable, "-m", "replay.cli", "--version"], capture_output=True, text=True)
    assert res.returncode == 0 and "0.1.0" in res.stdout
    assert run_cli("--version").stdout == res.stdout


def test_simulate_writes_the_canonical_csv(tmp_path):
    out = tmp_path / "run.csv"
    res = run_cli("simulate", "--law", "homing", "--a0", "66", "--da", "33", "--dpsi", "-90", "--target-ned", "0,0",
                  "--start", "-20,20,0", "--duration", "600", "-o", str(out))
    assert res.returncode == 0, res.stderr
    df = pd.read_csv(out)
    assert list(df.columns) == ["t", "x", "y", "psi", "u", "v", "r", "a_p", "a_s"]
    assert len(df) == 6001 and df.t.iloc[-1] == pytest.approx(600.0)
    assert set(df.a_p.unique()) <= {33.0, 99.0}
    assert np.hypot(df.x.iloc[-1], df.y.iloc[-1]) < 5.0
    assert "switches" in res.stdout


def test_simulate_with_a_fault_transits_first(tmp_path):
    out = tmp_path / "run.csv"
    res = run_cli("simulate", "--target-ned", "100,0", "--fault-at", "60", "--duration", "300", "-o", str(out))
    assert res.returncode == 0, res.stderr
    df = pd.read_csv(out)
    assert (df[df.t < 60].a_s > 0).all() and (df[df.t >= 60].a_s == 0).all()


@pytest.mark.parametrize("args, option", [
    (["--da", "70", "--a0", "50", "--target-ned", "0,0"], "--da"),
    (["--law", "homing"], "--target"),
    (["--target", "north,east"], "--target"),
    (["--target-ned", "0,0", "--controller-rate", "fast"], "--controller-rate"),
    (["--target-ned", "0,0", "--model", "nonexistent.json"], "--model"),
    (["--target-ned", "0,0", "--start", "1,2"], "--start"),
])
def test_bad_options_get_one_line_naming_the_option(tmp_path, args, option):
    out = tmp_path / "run.csv"
    res = run_cli("simulate", *args, "-o", str(out))
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and option in lines[0] and "Traceback" not in res.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_a_model_file_of_the_wrong_shape_is_bad_input(tmp_path):
    model = tmp_path / "model.json"
    model.write_text('{"L": 0.25}')
    res = run_cli("simulate", "--target-ned", "0,0", "--model", str(model), "-o", str(tmp_path / "run.csv"))
    assert res.returncode == 2 and "lacks parameter" in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_a_current_faster_than_the_drift_warns_but_runs(tmp_path):
    out = tmp_path / "run.csv"
    res = run_cli("simulate", "--target-ned", "0,0", "--current", "0,0.2", "--duration", "50", "-o", str(out))
    assert res.returncode == 0 and "V_f" in res.stderr and out.exists()


def test_unknown_output_format_leaves_nothing(tmp_path):
    out = tmp_path / "run.xyz"
    res = run_cli("simulate", "--target-ned", "0,0", "-o", str(out))
    assert res.returncode == 2 and ".xyz" in res.stderr and not out.exists()


def test_homing_law_direction_in_csv_matches_the_target(tmp_path):
    out = tmp_path / "run.csv"
    run_cli("simulate", "--target-ned", "0,0", "--start", "-200,0,0", "--dpsi", "-64.4", "--a0", "45", "--da", "15",
            "--duration", "900", "-o", str(out))
    df = pd.read_csv(out)
    late = df[df.t > 200]
    course = math.degrees(math.atan2(late.y.iloc[-1] - late.y.iloc[0], late.x.iloc[-1] - late.x.iloc[0]))
    assert abs(course) < 5.0  # the target is due North


def test_simulate_writes_a_ros2_mission_log_with_sensor_models(tmp_path):
    from replay.logs import open_log

    out = tmp_path / "run.mcap"
    res = run_cli("simulate", "--target-ned", "0,0", "--start", "-30,10,0", "--duration", "300", "--gps-rate", "2",
                  "--gps-noise", "0.2", "--compass-noise", "0.5", "--dvl-rate", "5", "--seed", "3",
                  "--name", "mred", "-o", str(out))
    assert res.returncode == 0, res.stderr
    log = open_log(out)
    topics = {t.name: t for t in log.topics}
    assert set(topics) == {"/mred/odom", "/mred/gps", "/mred/thrusters/port", "/mred/thrusters/starboard"}
    assert abs(topics["/mred/gps"].rate_hz - 2.0) < 0.05 and abs(topics["/mred/odom"].rate_hz - 10.0) < 0.1
    assert {"u", "v"} <= set(log.table.columns)  # the DVL gives surge and sway
    md = log.table.attrs["metadata"]
    assert md["seed"] == 3 and md["target"] == [0.0, 0.0] and md["law"]["law"] == "homing"
    assert md["params"]["m_u"] == 37.0 and md["sensors"]["gps_noise_m"] == 0.2


def test_the_seed_makes_runs_reproducible(tmp_path):
    a, b, c = (tmp_path / n for n in ("a.mcap", "b.mcap", "c.mcap"))
    for path, seed in ((a, 1), (b, 1), (c, 2)):
        assert run_cli("simulate", "--target-ned", "0,0", "--duration", "60", "--seed", str(seed), "-o", str(path)).returncode == 0
    from replay.logs import read_log

    assert np.array_equal(read_log(a).x, read_log(b).x) and not np.array_equal(read_log(a).x, read_log(c).x)
