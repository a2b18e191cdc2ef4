"""Multi-phase calibration trials: three level pairs back to back, a constant-command phase
for the current, a vehicle that is not MEDUSA, a current of 0.3 V_f, GPS 0.5 m at 1 Hz,
compass 1 deg, a 10 Hz controller. The truth of each phase is the model's own limit cycle at
its levels (a noiseless reference simulation, sim.limit_cycle), not our estimator's output."""
import dataclasses
import json
import math

import numpy as np
import pandas as pd
import pytest

from estimators.phases import calibrate_trial, split_phases
from sim import MEDUSA, ConstantLaw, DirectionLaw, limit_cycle, simulate
from sim.sensors import SensorConfig
from tests.conftest import run_cli
from tests.test_estimators import as_logged

VEHICLE = dataclasses.replace(MEDUSA, m_u=MEDUSA.m_u * 1.4, m_r=MEDUSA.m_r * 0.7, X_uu=MEDUSA.X_uu * 1.5,
                              N_r=MEDUSA.N_r * 1.3)
PAIRS = [(45, 15), (60, 25), (75, 20)]
SENSORS = SensorConfig(gps_rate=1.0, gps_noise_m=0.5)
# (law, duration): a spiral, circles at a constant command, two more spirals, and a spiral
# too short to calibrate (three switching periods, the first of them transient)
SEGMENTS = [(DirectionLaw(*PAIRS[0]), 600.0), (ConstantLaw(50), 300.0), (DirectionLaw(*PAIRS[1]), 600.0),
            (DirectionLaw(*PAIRS[2]), 600.0), (DirectionLaw(60, 15), 60.0)]
BOUNDS = np.cumsum([0.0] + [d for _, d in SEGMENTS])


@pytest.fixture(scope="module")
def truths():
    return [limit_cycle(VEHICLE, a0, da, controller_rate=10.0) for a0, da in PAIRS]


def trial(truths, seed=0, heading=0.0, current_dir=1.0):
    vf = min(t.v_f for t in truths)
    cur = (0.3 * vf * math.cos(current_dir), 0.3 * vf * math.sin(current_dir))
    parts, state, nu, t0 = [], (0.0, 0.0, heading), (0.0, 0.0, 0.0), 0.0
    for law, dur in SEGMENTS:
        tr = simulate(VEHICLE, law, start=state, nu0=nu, duration=dur, current=cur, t0=t0, output_rate=20.0)
        parts.append(tr.iloc[1:] if parts else tr)
        last = tr.iloc[-1]
        state, nu, t0 = (last.x, last.y, last.psi), (last.u, last.v, last.r), float(last.t)
    return pd.concat(parts, ignore_index=True), cur


def test_the_phases_are_found_at_the_right_times(truths):
    truth, _ = trial(truths)
    df = as_logged(truth, SENSORS, seed=1)
    ph = split_phases(df.t.to_numpy(), df.a_p.to_numpy(), df.a_s.to_numpy())
    assert [p.kind for p in ph] == ["spiral", "constant", "spiral", "spiral", "spiral"]
    assert [(p.a0, p.da) for p in ph if p.kind == "spiral"] == [*PAIRS, (60, 15)]
    starts = np.array([p.start for p in ph])
    assert np.all(np.abs(starts[1:] - BOUNDS[1:-1]) <= 0.1 + 1e-9)  # within one control tick


def test_each_phase_meets_the_accuracy_target_through_the_real_ingest(truths, tmp_path):
    """Written as a mission MCAP and read back by the CLI, as a user's trial is."""
    from replay.logs.writer import write_mission_mcap
    from sim.sensors import sense

    truth, cur = trial(truths)
    path = tmp_path / "trial.mcap"
    write_mission_mcap(path, sense(truth, SENSORS, seed=2), 1_780_308_000_000_000_000, "x", (38.7, -9.2),
                       {"origin": [38.7, -9.2]}, 0.5)
    res = run_cli("calibrate", path, "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    spirals = out["phases"]
    assert len(spirals) == 4
    for p, t in zip(spirals[:3], truths):
        assert p["delta_psi_deg"] == pytest.approx(math.degrees(t.delta_psi), abs=1.5), p
        assert p["v_f"] == pytest.approx(t.v_f, rel=0.03), p
    short = spirals[3]
    assert short["delta_psi_deg"] is None and "period" in short["reason"]  # listed, with why
    assert out["current"]["n"] == pytest.approx(cur[0], abs=0.005) and out["current"]["e"] == pytest.approx(cur[1], abs=0.005)
    assert "constant-command" in out["current_source"]
    # the top-level keys are one phase's (the one with the most periods, said in "phase")
    assert out["delta_psi_deg"] == spirals[out["phase"] - 1]["delta_psi_deg"]
    res2 = run_cli("calibrate", path, "--json", "--phase", "1")
    assert json.loads(res2.stdout)["delta_psi_deg"] == spirals[0]["delta_psi_deg"]
    text = run_cli("calibrate", path).stdout
    assert text.count("Δψ = ") == 3 and "not calibrated" in text and "constant command a_p = 50" in text
    bad = run_cli("calibrate", path, "--phase", "9")
    assert bad.returncode == 2 and "4 spiral phases" in bad.stderr
    _the_report_has_a_section_per_phase(path, spirals, tmp_path)


def _the_report_has_a_section_per_phase(path, spirals, tmp_path):
    """Before, the report showed one phase of three, and its spiral figure drew the drift with
    the current still in it (the legend's 8.01 cm/s against the table's 6.56)."""
    import re

    report = tmp_path / "trial.html"
    res = run_cli("calibrate", path, "--report", report)
    assert res.returncode == 0 and f"wrote {report}" in res.stdout
    page = report.read_text(encoding="utf-8")
    parts = re.split(r"<h2>", page)
    for k, p in enumerate(spirals, start=1):
        (sec,) = [x for x in parts if x.startswith(f"Phase {k}: a0 = {p['a0']:g}, Δa = {p['da']:g}")]
        text = " ".join(re.sub(r"<[^>]+>", " ", sec).split())
        if p["delta_psi_deg"] is None:
            assert "Not calibrated" in text and sec.count("<svg") == 0
            continue
        assert sec.count("<svg") == 2
        # the figure's numbers are the table's: the title's Δψ, the legend's V_f
        assert f"Δψ = {p['delta_psi_deg']:.2f}° from the switching axis to the drift less the current" in text
        assert f"drift less the current: V_f = {100 * p['v_f']:.2f} cm/s" in text
        assert f"{100 * p['v_f']:.2f} cm/s" in text.split("period T")[0]  # the table's V_f row
        assert "positions: one every 1.0 s" in text  # 1 Hz GPS behind the track


def test_the_spiral_figure_draws_the_drift_the_title_gives(truths):
    """The solid line of the spiral figure is the drift less the current: its direction from the
    switching axis is the calibration's Δψ and its length over the centroids' span its V_f."""
    import matplotlib.pyplot as plt

    from replay.figures import calibration_figures

    truth, _ = trial(truths)
    df = as_logged(truth, SENSORS, seed=4)
    res = calibrate_trial(df)
    for r in res.phases:
        cal = r.calibration
        if cal is None:
            continue
        figs = [f for _, f in calibration_figures(cal, df)]
        ax = figs[0].axes[0]
        (line,) = [ln for ln in ax.lines if ln.get_label().startswith("drift less the current")]
        e, n = line.get_xdata(), line.get_ydata()
        ct = cal.detail["centroid_t"]
        course = math.atan2(e[1] - e[0], n[1] - n[0])
        assert math.remainder(course - cal.axis - cal.delta_psi, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
        assert math.hypot(e[1] - e[0], n[1] - n[0]) / (ct[-1] - ct[0]) == pytest.approx(cal.v_f, rel=1e-9)
        for f in figs:
            plt.close(f)


def test_the_intervals_cover_the_truth_in_90_percent_of_40_trials(truths):
    hit = {"dpsi": 0, "vf": 0}
    n = 40
    for seed in range(n):
        truth, _ = trial(truths, seed, heading=0.4 * seed, current_dir=0.9 * seed)
        tc = calibrate_trial(as_logged(truth, SENSORS, seed=100 + seed))
        for r, t in zip(tc.phases[:3], truths):
            c = r.calibration
            hit["dpsi"] += c.delta_psi_ci[0] <= t.delta_psi <= c.delta_psi_ci[1]
            hit["vf"] += c.v_f_ci[0] <= t.v_f <= c.v_f_ci[1]
    assert hit["dpsi"] / (3 * n) >= 0.9 and hit["vf"] / (3 * n) >= 0.9, hit


def test_a_single_spiral_log_keeps_its_keys_and_gains_one_phase():
    from pathlib import Path

    res = run_cli("calibrate", Path(__file__).resolve().parent.parent / "sample_logs" / "trial.csv", "--json")
    out = json.loads(res.stdout)
    assert len(out["phases"]) == 1 and "phase" not in out
    assert out["phases"][0]["delta_psi_deg"] == out["delta_psi_deg"] and out["phases"][0]["a0"] == 45
