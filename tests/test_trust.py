"""Numbers a user can trust (issue 9): reproducible output, the model's and the current's
provenance, guards against misuse, and errors that name what the user typed.

Each guard is run through the real CLI in a subprocess, as a user meets it."""
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.conftest import run_cli

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = ROOT / "sample_logs"


def strict_json(text: str):
    """json.loads that fails on NaN/Infinity, which are not JSON."""
    def bad(c):
        raise AssertionError(f"not strict JSON: {c}")
    return json.loads(text, parse_constant=bad)


def one_line_error(res, *words):
    assert res.returncode == 2, (res.returncode, res.stderr)
    # progress lines ("auv-replay: [  0.0 s] ingesting ...") may come before the error
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip() and not ln.startswith("auv-replay: [")]
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


# --- 1. reproducible ---------------------------------------------------------------------

def readme_block() -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"```\n(fault at .*?)```", text, re.S)
    assert m, "the README shows the main job's output"
    return m.group(1)


@pytest.mark.slow(70)
def test_the_readme_block_is_what_a_fresh_clone_prints_cold_warm_and_on_one_thread(tmp_path):
    """The README's first command, run as written from the checkout, with numba's cache
    cold (an empty NUMBA_CACHE_DIR), then warm, then warm on one thread."""
    venv_bin = str(Path(sys.executable).parent)
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if p != venv_bin)
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "numba-cache")
    cmd = [sys.executable, "-m", "replay.cli", "replay", "sample_logs/incident.mcap"]
    outs = []
    for extra in ({}, {}, {"NUMBA_NUM_THREADS": "1"}):
        res = subprocess.run(cmd, cwd=ROOT, env={**env, **extra}, capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr
        outs.append(res.stdout)
    assert any((tmp_path / "numba-cache").rglob("*.nbi")), "the first run compiled into the empty cache"
    from tests.conftest import same_math_as_the_samples, same_text_but_last_digits

    if same_math_as_the_samples():  # the processor the README's block was printed on rounds alike
        assert outs[0] == readme_block(), "README block differs from a cold-cache run"
    else:  # another rounds some last bits of sin, exp ... differently: the README says so
        assert same_text_but_last_digits(outs[0], readme_block()), "README block differs beyond the last digits"
    assert outs[1] == outs[0], "warm cache prints other numbers than cold"
    assert outs[2] == outs[0], "one thread prints other numbers than two"
    the_sample_incident_is_what_its_script_made(outs[0])
    # the printed ways to open the recording run from this shell
    m = re.search(r"open it paused at the fault: (\S+) view \S+; or with (\S+) ", outs[0])
    for program, bare in ((m.group(1), "auv-replay"), (m.group(2), "rerun")):
        assert (ROOT / program).exists() or program == bare


def the_sample_incident_is_what_its_script_made(text: str):
    """What sample_logs/make_samples.py put into the incident, read from the main command's
    output: the starboard thruster lost at 60 s, law (22) with MEDUSA's Δψ of about -90°, a
    2 cm/s current setting East; and the fitted model predicts the time to the radius within
    10 %. (test_replay holds the ±0.5 cm/s criterion of the current on incidents of its own.)"""
    fault = float(re.search(r"^fault at ([\d.]+) s", text, re.M).group(1))
    assert fault == pytest.approx(60.0, abs=0.2)
    dpsi = float(re.search(r"^onboard controller: .*Δψ̂ = (-?[\d.]+)°", text, re.M).group(1))
    assert dpsi == pytest.approx(-90.0, abs=2.0)
    logged, predicted = map(float, re.search(r"^time to 10 m +(\d+) s +(\d+) s", text, re.M).groups())
    assert predicted == pytest.approx(logged, rel=0.10)
    n, e = map(float, re.search(r"current (-?[\d.]+) N (-?[\d.]+) E cm/s \(fitted", text).groups())
    assert 1.0 < e < 3.0 and abs(n) < 1.0


# --- 2. the model keeps its current; provenance ------------------------------------------

@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    """A model file as `fit -o` writes it, with MEDUSA's parameters and a current that is
    not the log's (so its use shows)."""
    from sim import MEDUSA

    path = tmp_path_factory.mktemp("model") / "model.json"
    path.write_text(json.dumps({"params": MEDUSA.to_dict(), "fit": {"current": {"n": 0.004, "e": 0.013}}}))
    return path


def replay_json(tmp_path, *args):
    res = run_cli("replay", SAMPLES / "incident.mcap", "--json", "--rrd", tmp_path / "r.rrd", *args)
    assert res.returncode == 0, res.stderr
    return strict_json(res.stdout)


def test_a_model_file_keeps_its_current(tmp_path, model_file):
    out = replay_json(tmp_path, "--model", model_file)
    assert out["current"]["n"] == 0.004 and out["current"]["e"] == 0.013
    assert out["current"]["source"] == f"from {model_file}"
    assert out["model"]["description"] == str(model_file)


def test_a_given_current_overrides_the_file(tmp_path, model_file):
    out = replay_json(tmp_path, "--model", model_file, "--current", "0,0")
    assert out["current"]["n"] == 0 and out["current"]["e"] == 0
    assert out["current"]["source"] == "given by --current"


def test_vehicle_medusa_estimates_the_current_and_tries_the_models_own_dpsi(tmp_path):
    """The sample was made with MEDUSA under 2 cm/s East (make_samples.py): with the model
    held at the truth, the estimated current is the truth within 0.3 cm/s; with zero
    current the prediction took 153 s and made 46 switches against the logged 196 s / 186."""
    out = replay_json(tmp_path, "--vehicle", "medusa", "--what-if", "dpsi=-60")
    cur = out["current"]
    assert cur["source"] == "estimated from the log, the model held fixed"
    assert cur["e"] == pytest.approx(0.02, abs=0.003) and cur["n"] == pytest.approx(0.0, abs=0.003)
    assert cur["ci"]["e"][0] <= 0.02 <= cur["ci"]["e"][1]
    assert out["predicted"]["time_to_radius_s"] == pytest.approx(out["logged"]["time_to_radius_s"], rel=0.1)
    assert out["predicted"]["switches"] == pytest.approx(out["logged"]["switches"], rel=0.1)
    labels = [w["label"] for w in out["what_if"]]
    assert any("model's own" in label for label in labels) and any("dpsi=-60" in label for label in labels)


# --- 3. guards ---------------------------------------------------------------------------

def test_calibrate_refuses_a_homing_log():
    res = run_cli("calibrate", SAMPLES / "incident.mcap")
    assert res.returncode == 3, res.stderr
    assert "load this onboard" not in res.stdout and res.stdout == ""
    assert "homing" in res.stderr and "auv-replay replay" in res.stderr


@pytest.fixture(scope="module")
def trial90(tmp_path_factory):
    """Law (22) about σ = 90°: the noiseless canonical table of `simulate`."""
    path = tmp_path_factory.mktemp("trial") / "trial90.csv"
    res = run_cli("simulate", "--law", "direction", "--axis", "90", "--a0", "45", "--da", "15", "--duration", "400",
                  "-o", path)
    assert res.returncode == 0, res.stderr
    return path


def test_a_given_axis_the_switches_contradict_is_refused():
    line = one_line_error(run_cli("calibrate", SAMPLES / "trial.csv", "--axis", "90"), "--axis 90")
    assert "disagrees" in line and re.search(r"-?0\.\d\d°", line), line  # the inferred axis, near 0


def test_an_axis_typed_in_radians_is_refused_and_said_so(trial90):
    line = one_line_error(run_cli("calibrate", trial90, "--axis", "1.5708"), "--axis 1.5708")
    assert "radians" in line


def test_the_right_axis_is_accepted(trial90):
    res = run_cli("calibrate", trial90, "--axis", "90", "--json")
    assert res.returncode == 0, res.stderr
    assert strict_json(res.stdout)["switch_axis_deg"] == 90


def test_swapped_lat_lon_target_is_refused():
    line = one_line_error(run_cli("replay", SAMPLES / "medusa_bag", "--target", "-9.2255,38.6925"), "--target")
    assert "swapped" in line and "km" in line


def test_a_far_metric_target_is_refused(tmp_path):
    one_line_error(run_cli("replay", SAMPLES / "incident.mcap", "--target-ned", "1e6,0", "--rrd", tmp_path / "a.rrd"),
                   "--target-ned", "km")


def test_target_ned_in_degrees_is_warned_about(tmp_path):
    res = run_cli("replay", SAMPLES / "medusa_bag", "--target-ned", "38.69,-9.22", "--vehicle", "medusa", "--json",
                  "--rrd", tmp_path / "b.rrd")
    assert res.returncode == 0, res.stderr
    assert "looks like degrees" in res.stderr


BAD_OPTIONS = [
    ("calibrate", "--axis", "nan"), ("calibrate", "--axis", "inf"), ("calibrate", "--axis", "1e300"),
    ("calibrate", "--from", "nan"),
    ("simulate", "--a0", "nan"), ("simulate", "--heading", "nan"), ("simulate", "--surge", "nan"),
    ("simulate", "--gps-noise", "inf"), ("simulate", "--duration", "inf"), ("simulate", "--duration", "1e12"),
    ("simulate", "--output-rate", "inf"), ("simulate", "--seed", "-1"), ("simulate", "--gps-rate", "1e6"),
    ("simulate", "--gps-dropouts", "1e9"),
    ("replay", "--controller-rate", "1e6"), ("replay", "--connect", "not a url"), ("replay", "--radius", "nan"),
    ("replay", "--current", "nan,0"), ("replay", "--rrd", ""),
]


@pytest.mark.parametrize("cmd,option,value", BAD_OPTIONS)
def test_nan_inf_and_absurd_options_are_bad_input(tmp_path, cmd, option, value):
    if cmd == "simulate":
        out = tmp_path / "o.mcap"
        args = ["simulate", "--target-ned", "0,0", "--fault-at", "10", option, value, "-o", out]
    elif cmd == "calibrate":
        out = None
        args = ["calibrate", SAMPLES / "trial.csv", option, value]
    else:
        out = tmp_path / "o.rrd"
        args = ["replay", SAMPLES / "incident.mcap", option, value] + (["--rrd", out] if option != "--rrd" else [])
    one_line_error(run_cli(*args), option)
    if out is not None:
        assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("edit,words", [
    ({"m_u": 1e300}, ("m_u", "1e+300")), ({"X_u": -1e300}, ("X_u",)), ({"N_r": 0.0, "N_rr": 0.0}, ("no damping",)),
])
def test_absurd_model_files_are_bad_input(tmp_path, edit, words):
    from sim import MEDUSA

    path = tmp_path / "m.json"
    path.write_text(json.dumps({"params": {**MEDUSA.to_dict(), **edit}}))
    one_line_error(run_cli("replay", SAMPLES / "incident.mcap", "--model", path, "--rrd", tmp_path / "o.rrd"),
                   "--model", *words)
    one_line_error(run_cli("simulate", "--model", path, "--target-ned", "0,0", "-o", tmp_path / "o.csv"), "--model")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json"]


@pytest.fixture(scope="module")
def spiral_csv(tmp_path_factory):
    """A noisy law-(11) trial as a CSV of metres and degrees (rng seeded)."""
    from sim import MEDUSA, DirectionLaw, simulate

    tr = simulate(MEDUSA, DirectionLaw(45, 15), duration=600.0, output_rate=10.0)
    rng = np.random.default_rng(1)
    return pd.DataFrame({"t": tr.t, "x": tr.x + rng.normal(0, 0.3, len(tr)), "y": tr.y + rng.normal(0, 0.3, len(tr)),
                         "heading": np.degrees(tr.psi.to_numpy()) % 360, "a_p": tr.a_p, "a_s": tr.a_s})


def calibrate_csv(tmp_path, df, name):
    path = tmp_path / f"{name}.csv"
    df.to_csv(path, index=False)
    return run_cli("calibrate", path, "--json")


def test_absurd_samples_are_dropped_and_counted(tmp_path, spiral_csv):
    clean = strict_json(calibrate_csv(tmp_path, spiral_csv, "clean").stdout)
    for col, value, what in (("x", 1e20, "x"), ("heading", 1e300, "heading"), ("y", 5e4, "y")):
        d = spiral_csv.copy()
        d.loc[3000, col] = value
        res = calibrate_csv(tmp_path, d, col)
        assert res.returncode == 0, res.stderr
        out = strict_json(res.stdout)
        # without the guard: x 1e20 moved Δψ from -64.6° to -90.3°; a heading of 1e300 gave a CI of -inf … inf
        assert out["delta_psi_deg"] == pytest.approx(clean["delta_psi_deg"], abs=0.05), col
        assert all(math.isfinite(v) for v in out["delta_psi_ci_deg"])
        assert re.search(rf"1 non-physical {what} sample", res.stderr), res.stderr


def test_a_clock_reset_is_refused_where_it_happens(tmp_path, spiral_csv):
    d = spiral_csv.copy()
    d.loc[3000:, "t"] -= 300.0
    line = one_line_error(calibrate_csv(tmp_path, d, "reset"), "jumps back by 299.9 s", "sample 3000")
    assert "split" in line


def test_a_log_merely_out_of_order_is_still_sorted(tmp_path, spiral_csv):
    d = spiral_csv.copy()
    d.iloc[[100, 101]] = d.iloc[[101, 100]].to_numpy()
    res = calibrate_csv(tmp_path, d, "swap")
    assert res.returncode == 0, res.stderr


# --- 4. errors name what the user typed --------------------------------------------------

def test_a_missing_input_is_named_as_the_input(tmp_path):
    line = one_line_error(run_cli("replay", "nosuchdir/incident.mcap", cwd=tmp_path), "nosuchdir/incident.mcap")
    assert "no such file" in line and "-o" not in line


@pytest.mark.parametrize("rrd,words", [("nodir/x.rrd", ("--rrd", "nodir")), ("x.txt", ("--rrd", ".txt"))])
def test_rrd_errors_name_rrd(tmp_path, rrd, words):
    one_line_error(run_cli("replay", SAMPLES / "incident.mcap", "--rrd", rrd, cwd=tmp_path), *words)


def test_a_missing_model_is_named_as_the_model(tmp_path):
    line = one_line_error(run_cli("replay", SAMPLES / "incident.mcap", "--model", "nosuch.json", cwd=tmp_path),
                          "--model", "nosuch.json")
    assert "--vehicle" not in line


def test_a_folder_of_several_logs_lists_them(tmp_path):
    for name in ("a.mcap", "b.csv"):
        (tmp_path / name).write_bytes((SAMPLES / ("incident.mcap" if name.endswith("mcap") else "trial.csv")).read_bytes())
    one_line_error(run_cli("replay", ".", cwd=tmp_path), "a.mcap", "b.csv", "pass one")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.mcap", "b.csv"]


def test_quiet_and_verbose_after_the_subcommand():
    res = run_cli("calibrate", SAMPLES / "trial.csv", "-q")
    assert res.returncode == 0 and res.stderr == "" and "Δψ" in res.stdout
    loud = run_cli("info", SAMPLES / "trial.csv", "-v")
    assert loud.returncode == 0, loud.stderr


def test_make_samples_without_the_project_says_how_to_run_it():
    res = subprocess.run([sys.executable, "-S", str(SAMPLES / "make_samples.py"), "/nonexistent"], capture_output=True,
                         text=True, cwd="/")
    assert res.returncode != 0 and "Traceback" not in res.stderr
    assert ".venv/bin/python sample_logs/make_samples.py" in res.stderr


@pytest.mark.slow
def test_two_replays_write_the_same_recording_data(tmp_path):
    """Not the same .rrd bytes (Rerun's chunk and row ids are time-based), but the same data,
    by the bundled `rerun rrd compare --unordered`; a different what-if is told apart."""
    import shutil

    rerun = Path(sys.executable).parent / "rerun"
    rerun = str(rerun) if rerun.exists() else shutil.which("rerun")
    paths = []
    for k, extra in enumerate(((), (), ("--what-if", "dpsi=-70"))):
        out = tmp_path / f"r{k}.rrd"
        res = run_cli("replay", SAMPLES / "incident.mcap", "--vehicle", "medusa", "--rrd", out, "-q", *extra)
        assert res.returncode == 0, res.stderr
        paths.append(out)
    same = subprocess.run([rerun, "rrd", "compare", "--unordered", *map(str, paths[:2])], capture_output=True)
    other = subprocess.run([rerun, "rrd", "compare", "--unordered", str(paths[0]), str(paths[2])], capture_output=True)
    assert same.returncode == 0, same.stderr[-2000:]
    assert other.returncode != 0
