"""`auv-replay levels`: the onboard table from a model. The truth is the reference
simulation of the model's limit cycle (sim.limit_cycle, the paper's averaging procedure over
40 settled periods, one run at a time), not the table's own batch."""
import csv
import json
import math

import pytest

from sim import MEDUSA, limit_cycle
from tests.conftest import run_cli


def test_the_table_is_the_models_limit_cycle_at_every_pair(tmp_path):
    out = tmp_path / "table.csv"
    res = run_cli("levels", "--vehicle", "medusa", "--a0", "45,66", "--da", "15,33", "--json", "-o", out)
    assert res.returncode == 0, res.stderr
    assert "levels: 4 of 4 limit cycles" in res.stderr  # the progress line, at least the last
    j = json.loads(res.stdout)
    rows = {(r["a0"], r["da"]): r for r in j["rows"]}
    assert set(rows) == {(45, 15), (45, 33), (66, 15), (66, 33)}  # every pair: Δa <= a0 and a0 + Δa <= 100
    for (a0, da), r in rows.items():
        ref = limit_cycle(MEDUSA, a0, da, controller_rate=10.0)
        assert r["delta_psi_deg"] == pytest.approx(math.degrees(ref.delta_psi), abs=0.1)
        assert r["v_f"] == pytest.approx(ref.v_f, rel=0.005)
        assert r["period_s"] == pytest.approx(ref.period, rel=0.01)
        assert r["d_max_m"] == pytest.approx(ref.d_max, rel=0.02)
        assert 0 < r["turn_radius_m"] < r["excursion_m"] * 3 and r["delta_psi_deg_ci"] is None  # no uncertainty given
    with open(out) as f:
        table = list(csv.DictReader(f))
    assert len(table) == 4 and float(table[0]["delta_psi_deg"]) == pytest.approx(rows[(45, 15)]["delta_psi_deg"], abs=1e-4)


def test_only_feasible_pairs_are_computed_and_the_rest_say_why():
    res = run_cli("levels", "--vehicle", "medusa", "--a0", "30:90:20", "--da", "10:40:10", "--json", "--samples", "0")
    j = json.loads(res.stdout)
    want = {(a, d) for a in (30, 50, 70, 90) for d in (10, 20, 30, 40) if d <= a and a + d <= 100}
    assert {(r["a0"], r["da"]) for r in j["rows"]} == want
    assert len(j["skipped"]) == 16 - len(want) and all(s["reason"] for s in j["skipped"])


def test_intervals_and_the_recommendation_against_a_current():
    res = run_cli("levels", "--vehicle", "medusa", "--a0", "40:60:10", "--da", "10:30:10", "--param-sd", "0.05",
                  "--samples", "60", "--current", "0.06", "--json")
    j = json.loads(res.stdout)
    for r in j["rows"]:
        lo, hi = r["v_f_ci"]
        assert lo <= r["v_f"] <= hi and r["delta_psi_deg_ci"][0] <= r["delta_psi_deg"] <= r["delta_psi_deg_ci"][1]
        assert r["qualifies"] == (lo >= 1.2 * 0.06)  # V_f's low end beats the current with the 20 % margin
    ok = [r for r in j["rows"] if r["qualifies"]]
    rec = j["recommendation"]
    best = max(ok, key=lambda r: r["margin"])
    assert rec["best"] == {"a0": best["a0"], "da": best["da"]}
    assert rec["smallest_a0"]["a0"] == min(r["a0"] for r in ok)


def test_bad_levels_input_is_one_line(tmp_path):
    for args, msg in ((["--a0", "30:90"], "START:STOP:STEP"), (["--a0", "120"], "0 to 100"), ([], None),
                      (["-o", tmp_path / "t.txt"], ".csv")):
        base = ["levels"] + (["--vehicle", "medusa"] if msg is not None else [])
        res = run_cli(*base, *args)
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert (msg or "--model") in res.stderr
    assert not list(tmp_path.iterdir())


def test_a_table_beyond_the_budget_is_refused_before_any_work(tmp_path):
    """Before: `--a0 0:100:0.1 --da 0:50:0.1 --samples 10000` started ~3e9 limit cycles (its
    runs' list alone beyond the machine's memory). Now one line, exit 2, at once, with the
    table's size and the option that raises the budget; a table within it still runs."""
    import time

    t0 = time.perf_counter()
    res = run_cli("levels", "--vehicle", "medusa", "--param-sd", "0.05", "--a0", "0:100:0.1", "--da", "0:50:0.1",
                  "--samples", "10000")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "limit cycles" in res.stderr and "--max-cycles" in res.stderr and "pairs" in res.stderr, res.stderr
    assert time.perf_counter() - t0 < 20
    # the count is pairs x (draws + 1): 2 pairs x 4 = 8 runs fit a budget of 8, not of 7
    args = ["levels", "--vehicle", "medusa", "--param-sd", "0.05", "--a0", "50", "--da", "10,20", "--samples", "3"]
    assert run_cli(*args, "--max-cycles", "7").returncode == 2
    assert run_cli(*args, "--max-cycles", "8", "--json").returncode == 0


@pytest.mark.slow
def test_a_model_fitted_to_a_trial_predicts_pairs_the_trial_never_used(tmp_path):
    """Fit the multi-phase trial (three level pairs of a vehicle that is not MEDUSA), then the
    table at two pairs it never ran; and the consistency check against the trial agrees for
    that model and flags MEDUSA's."""
    from replay.logs.writer import write_mission_mcap
    from sim.sensors import sense
    from tests.test_phases import PAIRS, SENSORS, VEHICLE, trial

    truths = [limit_cycle(VEHICLE, a0, da, controller_rate=10.0) for a0, da in PAIRS]
    truth, _ = trial(truths)
    log = tmp_path / "trial.mcap"
    write_mission_mcap(log, sense(truth, SENSORS, seed=2), 1_780_308_000_000_000_000, "x", (38.7, -9.2),
                       {"origin": [38.7, -9.2]}, 0.5)
    model = tmp_path / "model.json"
    assert run_cli("fit", log, "-o", model, "-q").returncode == 0
    res = run_cli("levels", "--model", model, "--a0", "50,60,70,90", "--da", "10,15,20", "--samples", "100", "--json",
                  "--log", log, "--plot", tmp_path / "t.png", "--current", "0.03")
    assert res.returncode == 0, res.stderr
    j = json.loads(res.stdout)
    rows = {(r["a0"], r["da"]): r for r in j["rows"]}
    for a0, da in ((50, 20), (70, 15)):
        ref = limit_cycle(VEHICLE, a0, da, controller_rate=10.0)
        assert rows[(a0, da)]["delta_psi_deg"] == pytest.approx(math.degrees(ref.delta_psi), abs=2.0)
        assert rows[(a0, da)]["v_f"] == pytest.approx(ref.v_f, rel=0.04)
    assert "covariance" in j["uncertainty"]
    checked = [c for c in j["consistency"] if c["agrees"] is not None]
    assert len(checked) == 3 and all(c["agrees"] for c in checked)
    assert all(c["v_f_difference"] is not None for c in checked)  # V_f is compared too, not Δψ alone
    # what the trial ran at is known (from fit -o and --log); beyond it is the model's extrapolation
    assert {tuple(p) for p in j["tested_levels"]} >= {tuple(map(float, p)) for p in PAIRS}
    assert rows[(60, 20)]["extrapolated"] is False and rows[(90, 10)]["extrapolated"] is True
    rec = j["recommendation"]
    for pick in (rec["best"], rec["smallest_a0"]):
        if pick is not None:
            assert rows[(pick["a0"], pick["da"])]["extrapolated"] is False
    # no interval ends at the value it is an interval of
    for r in j["rows"]:
        if r.get("delta_psi_deg_ci"):
            lo, hi = r["delta_psi_deg_ci"]
            assert lo < r["delta_psi_deg"] < hi
    assert (tmp_path / "t.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    wrong = run_cli("levels", "--vehicle", "medusa", "--a0", "50", "--da", "15", "--log", log)
    assert wrong.returncode == 0 and wrong.stdout.count("DISAGREE") == 3
    # the same model, said by its fit not to have converged: no pair is a value to load
    data = json.loads(model.read_text())
    assert data["fit"]["converged"] is True
    data["fit"]["converged"] = False
    creeping = tmp_path / "creeping.json"
    creeping.write_text(json.dumps(data))
    res = run_cli("levels", "--model", creeping, "--a0", "50,60", "--da", "15,20", "--samples", "20", "--json",
                  "--current", "0.03")
    assert res.returncode == 0, res.stderr
    j = json.loads(res.stdout)
    assert all(r["determined"] is False and "did not converge" in r["note"] for r in j["rows"] if r["settled"])
    assert j["recommendation"]["best"] is None and j["recommendation"]["smallest_a0"] is None


def _levels_fig():
    from replay.figures import levels_figure

    rows = [{"a0": a0, "da": da, "settled": True, "delta_psi_deg": -50.0 - a0 / 10 - da, "v_f": 0.05 + da / 1000,
             "extrapolated": (a0, da) == (50, 20), "qualifies": da == 20}
            for a0 in (40, 50) for da in (10, 20)]
    rec = {"current": 0.03, "margin": 0.2, "best": {"a0": 50, "da": 10}, "smallest_a0": {"a0": 40, "da": 20}}
    checks = [{"a0": 40, "da": 10, "agrees": False}, {"a0": 50, "da": 10, "agrees": True}]
    return levels_figure(rows, rec, tested=[(40, 10), (45, 15)], checks=checks)


def test_the_levels_plot_marks_the_recommended_tested_extrapolated_and_disagreeing_pairs():
    """Before, the plot had none of these marks: the recommendation, what a trial ran and a
    DISAGREE were in the text only."""
    fig = _levels_fig()
    labels = {h.get_label() for h in fig.legends[0].legend_handles}
    assert {"tested (a trial ran there)", "recommended: best margin", "recommended: smallest a0",
            "DISAGREE: model against the trial's calibration",
            "outside the tested pairs: the model's extrapolation"} <= labels
    for ax in fig.axes[:2]:  # the two maps (then their colour bars)
        marks = {c.get_label(): c.get_offsets().data.tolist() for c in ax.collections if c.get_label() in labels}
        # cell coordinates: a0 40, 50 are columns 0, 1 and Δa 10, 20 rows 0, 1; 45/15 lies between
        assert marks["recommended: best margin"] == [[1.0, 0.0]]
        assert marks["recommended: smallest a0"] == [[0.0, 1.0]]
        assert marks["tested (a trial ran there)"] == [[0.0, 0.0], [0.5, 0.5]]
        assert marks["DISAGREE: model against the trial's calibration"] == [[0.0, 0.0]]
        hatched = [p for p in ax.patches if p.get_hatch()]
        assert [(p.get_x(), p.get_y()) for p in hatched] == [(0.5, 0.5)]  # the cell of (50, 20)
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_a_parameter_the_fit_could_not_bound_is_held_and_a_pair_it_leaves_open_is_undetermined():
    """A fit of a real-looking trial gave Y_vv -0.003 ± 10 (a log variance of 1.3e7) and X_u at
    its bound: `levels` died of an overflow in exp. Now those are held in the draws; a pair
    whose interval is still wider than ±30° is UNDETERMINED, and never recommended."""
    import numpy as np

    from estimators.levels import MAX_LOG_SD, _mark_determined, draw_params, recommend

    names = ["m_u", "Y_vv", "X_u", "N_r"]
    cov = {"names": names, "matrix": np.diag([0.01, 1.3e7, 1e-7, 0.02]).tolist()}
    draws = draw_params(MEDUSA, {"m_u": 5.0, "Y_vv": 10.0, "N_r": 0.5}, 50, 0, cov)  # X_u: no standard error
    assert all(d.Y_vv == MEDUSA.Y_vv and d.X_u == MEDUSA.X_u for d in draws)  # held
    assert len({d.m_u for d in draws}) == 50 and len({d.N_r for d in draws}) == 50  # drawn
    assert MAX_LOG_SD**2 < 1.3e7
    wide = {"settled": True, "delta_psi_deg": -50.0, "v_f": 0.05, "delta_psi_deg_ci": [-140.0, 40.0],
            "v_f_ci": [0.01, 0.08]}
    slow = dict(wide, delta_psi_deg_ci=[-55.0, -45.0], v_f_ci=[-0.02, 0.09])
    fine = dict(wide, a0=60, da=20, delta_psi_deg_ci=[-55.0, -45.0], v_f_ci=[0.04, 0.06])
    for r in (wide, slow, fine):
        _mark_determined(r)
    assert (wide["determined"], slow["determined"], fine["determined"]) == (False, False, True)
    rows = [dict(wide, a0=50, da=20), dict(fine)]
    rec = recommend(rows, current=0.01)
    assert rec["best"] == {"a0": 60, "da": 20}


def test_draws_from_a_covariance_of_few_segments_are_a_t_with_its_degrees_of_freedom():
    """`fit -o` writes the covariance's degrees of freedom (segments less one): the draws are
    then a multivariate t, whose 95 % range of a log is t(dof) standard deviations each side
    (scipy.stats' quantile, a separate computation), not the normal's 1.96. A model file
    without them keeps the normal draws."""
    import numpy as np
    from scipy import stats

    from estimators.levels import draw_params

    sd, n = 0.1, 20000
    for dof, q in ((4, stats.t.ppf(0.975, 4)), (None, stats.norm.ppf(0.975))):
        cov = {"names": ["m_u"], "matrix": [[sd**2]]} | ({"dof": dof} if dof else {})
        z = np.log([d.m_u / MEDUSA.m_u for d in draw_params(MEDUSA, {"m_u": 1.0}, n, 3, cov)])
        lo, hi = np.percentile(z, [2.5, 97.5])
        assert abs((hi - lo) / 2 - q * sd) < 0.04 * q * sd, (dof, (hi - lo) / 2, q * sd)


def test_the_v_f_interval_keeps_the_models_own_error_where_the_draws_hardly_spread():
    """Parameters known to 1e-6 leave the draws almost one limit cycle; V_f's interval still
    holds the model's systematic 1 % (1 sd): ±1.96 % of V_f about the model's value, while
    Δψ's interval stays as narrow as its draws (the limit cycles' own numerical spread, about
    a tenth of a degree)."""
    import math

    from estimators.levels import VF_MODEL_SD, table

    se = {k: abs(v) * 1e-6 for k, v in MEDUSA.to_dict().items() if v}
    row, = table(MEDUSA, [(45.0, 15.0)], se, samples=20, seed=1)
    lo, hi = row["v_f_ci"]
    assert math.isclose((hi - lo) / 2, 1.959964 * VF_MODEL_SD * row["v_f"], rel_tol=1e-3)
    assert math.isclose((lo + hi) / 2, row["v_f"], rel_tol=1e-4)
    dlo, dhi = row["delta_psi_deg_ci"]
    assert dhi - dlo < 0.5
