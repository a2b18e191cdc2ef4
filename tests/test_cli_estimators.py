"""`auv-replay calibrate` and `fit` through the real entry point, on logs our simulator writes."""
import json

import pytest

from sim import VehicleParams
from tests.conftest import run_cli

CAL_KEYS = {"delta_psi_deg", "delta_psi_ci_deg", "v_f", "v_f_ci", "v_xf", "v_yf", "period_s", "cycles",
            "transient_end_s", "a0", "da", "switch_axis_deg", "current", "unmeasured_current_deg_per_cm_s", "positions",
            "warnings"}
FIT_KEYS = {"params", "param_stderr", "param_log_cov", "scale_fixed_by", "current", "current_ci", "limit_cycle", "nrmse", "converged", "warnings"}


@pytest.fixture(scope="module")
def trial(tmp_path_factory):
    path = tmp_path_factory.mktemp("cal") / "trial.mcap"
    res = run_cli("simulate", "--law", "direction", "--a0", "45", "--da", "15", "--duration", "600", "-o", path)
    assert res.returncode == 0, res.stderr
    return path


def test_calibrate_json_has_exactly_the_documented_keys(trial):
    res = run_cli("calibrate", trial, "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert set(out) == CAL_KEYS | {"phases"}  # a single-phase log: the keys it always had, and its one phase
    assert -66.0 < out["delta_psi_deg"] < -63.0 and out["a0"] == 45 and out["da"] == 15
    lo, hi = out["delta_psi_ci_deg"]
    assert lo < out["delta_psi_deg"] < hi


def test_calibrate_summary_says_what_to_load(trial):
    res = run_cli("calibrate", trial)
    assert res.returncode == 0 and "load this onboard" in res.stdout and "whole periods" in res.stdout


def test_too_short_a_window_exits_3(trial):
    res = run_cli("calibrate", trial, "--to", "60")
    assert res.returncode == 3 and "calibration needs 3" in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_an_empty_window_is_bad_input(trial):
    res = run_cli("calibrate", trial, "--from", "100", "--to", "50")
    assert res.returncode == 2 and "--from" in res.stderr


def test_a_constant_command_log_reports_the_current_and_exits_3(tmp_path):
    path = tmp_path / "circle.mcap"
    assert run_cli("simulate", "--law", "constant", "--a0", "45", "--current", "0,0.01", "--duration", "300",
                   "-o", path).returncode == 0
    res = run_cli("calibrate", path, "--json")
    assert res.returncode == 3 and "no spiral" in res.stderr
    out = json.loads(res.stdout)
    assert set(out) == CAL_KEYS and out["delta_psi_deg"] is None and abs(out["current"]["e"] - 0.01) < 0.004


@pytest.mark.slow
def test_fit_writes_a_model_the_simulator_loads(tmp_path):
    log = tmp_path / "homing.mcap"
    assert run_cli("simulate", "--target-ned", "0,0", "--start", "-20,20,0", "--duration", "1800", "-o", log).returncode == 0
    model = tmp_path / "model.json"
    res = run_cli("fit", log, "--json", "-o", model)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert set(out) == FIT_KEYS and out["scale_fixed_by"] == {"K": 0.0036}
    # its progress on stderr: each start of the first stage, then the whole log
    assert "fit: short segments from start 1 of" in res.stderr and "fit: the whole log" in res.stderr
    params = VehicleParams.load(model)
    import math

    from sim import MEDUSA, limit_cycle

    truth = limit_cycle(MEDUSA, 66, 33)  # the log's vehicle is MEDUSA
    assert params.K == 0.0036 and abs(out["limit_cycle"]["delta_psi_deg"] - math.degrees(truth.delta_psi)) < 2.0
    assert abs(out["limit_cycle"]["v_f"] / truth.v_f - 1) < 0.04
    again = run_cli("simulate", "--vehicle", model, "--target-ned", "0,0", "--duration", "60", "-o", tmp_path / "r.csv")
    assert again.returncode == 0, again.stderr


def test_fit_without_commands_names_the_role(tmp_path):
    path = tmp_path / "nav.csv"
    path.write_text("t,x,y,psi\n" + "\n".join(f"{i * 0.1},{i * 0.01},0,0" for i in range(3000)))
    res = run_cli("fit", path)
    assert res.returncode == 2 and "thruster commands" in res.stderr and "--topic" in res.stderr


def test_bad_fix_option(trial):
    res = run_cli("fit", trial, "--fix", "K")
    assert res.returncode == 2 and "--fix" in res.stderr


def test_calibrate_writes_a_report_of_the_trial(tmp_path):
    """The report says what the JSON says: Δψ with its CI, V_f, T, the axis, the transient, and
    draws one centroid per period used and the drift line through them."""
    import hashlib
    import json
    from pathlib import Path

    trial = Path(__file__).resolve().parent.parent / "sample_logs" / "trial.csv"
    report = tmp_path / "trial.html"
    res = run_cli("calibrate", trial, "--json", "--report", report)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["report"] == str(report)
    page = report.read_text(encoding="utf-8")
    assert "<script" not in page and "<link" not in page and page.count("<svg") == 2
    text = " ".join(__import__("re").sub(r"<[^>]+>", " ", page).split())
    lo, hi = out["delta_psi_ci_deg"]
    assert f"Δψ = {out['delta_psi_deg']:.2f}° (95 % CI {lo:.2f} … {hi:.2f}°)" in text
    assert f"{100 * out['v_f']:.2f} cm/s" in text and f"{out['period_s']:.2f} s" in text
    assert f"{out['switch_axis_deg']:.2f}°" in text and f"{out['transient_end_s']:.1f} s" in text
    assert f"period centroids ({out['cycles']})" in text
    if out["current"] is None:  # the drift line's slope is V_f when no current is taken out
        assert f"fitted drift: V_f = {100 * out['v_f']:.2f} cm/s" in text
    assert hashlib.sha256(trial.read_bytes()).hexdigest() in text


def test_calibrate_refuses_a_report_it_cannot_write(tmp_path):
    trial = __import__("pathlib").Path(__file__).resolve().parent.parent / "sample_logs" / "trial.csv"
    res = run_cli("calibrate", trial, "--report", tmp_path / "trial.docx")
    assert res.returncode == 2 and "--report" in res.stderr and ".html" in res.stderr and ".pdf" in res.stderr
    assert not (tmp_path / "trial.docx").exists()


def test_a_calibration_that_takes_a_while_says_so_on_stderr(monkeypatch, capsys):
    """A 16 h log takes seconds to read and calibrate: its stages are printed once 2 s have
    gone by; a short trial's stay silent (its stderr is as it was)."""
    import replay.cli.calibrate as cal_cli

    # one clock (the time module) for the printer and the gate: their starts, then two stages
    clock = iter([0.0, 0.0, 1.0, 3.5, 3.5])
    monkeypatch.setattr(cal_cli.time, "perf_counter", lambda: next(clock))
    progress = cal_cli._slow_progress()
    progress("read 576,000 rows; finding the spiral phases and calibrating")  # at 1.0 s: silent
    progress("calibrated; writing the report r.html")  # at 3.5 s
    err = capsys.readouterr().err
    assert "read 576,000 rows" not in err and "calibrated; writing the report r.html" in err
