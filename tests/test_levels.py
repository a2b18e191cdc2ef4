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
    # the model given what its own trial calibrated at the three pairs it ran (fit -o stores it)
    cond = j["conditioning"]
    assert cond["applied"] and {tuple(p) for p in cond["pairs"]} == {tuple(map(float, p)) for p in PAIRS}
    for r in cond["at_pairs"]:
        ref = math.degrees(limit_cycle(VEHICLE, r["a0"], r["da"], controller_rate=10.0).delta_psi)
        assert abs(r["conditioned_deg"] - ref) < 1.0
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
    _the_model_file_says_what_levels_may_claim(tmp_path, model)


def _the_model_file_says_what_levels_may_claim(tmp_path, model):
    """Variants of the fitted model's file, each changing one thing it says."""
    from tests.test_phases import PAIRS
    # the same model with a trial that calibrated 25° away at its pairs: it disagrees with its
    # own trial beyond both uncertainties, so no pair is a value to load
    data = json.loads(model.read_text())
    for ph in data["tested_calibrations"]["phases"]:
        ph["delta_psi_deg"] += 25.0
        ph["delta_psi_ci_deg"] = [v + 25.0 for v in ph["delta_psi_ci_deg"]]
    other = tmp_path / "other.json"
    other.write_text(json.dumps(data))
    res = run_cli("levels", "--model", other, "--a0", "50,60", "--da", "15,20", "--samples", "20")
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("UNDETERMINED: the model disagrees with its own trial") == 4
    # and where: each pair the trial ran is checked (one whose model interval is ±28° wide allows 25°)
    assert res.stdout.count("check a0 = ") == 3 and res.stdout.count("DISAGREE:") >= 2
    # a trial that measured no current: its calibrations hold whatever current there was, so
    # the model is not conditioned on them; it is checked against them, and where one of them
    # is 25° away that pair DISAGREEs and the others agree
    data = json.loads(model.read_text())
    data["tested_calibrations"]["current"] = None
    ph = data["tested_calibrations"]["phases"][1]
    ph["delta_psi_deg"] += 25.0
    ph["delta_psi_ci_deg"] = [v + 25.0 for v in ph["delta_psi_ci_deg"]]
    nocur = tmp_path / "nocurrent.json"
    nocur.write_text(json.dumps(data))
    res = run_cli("levels", "--model", nocur, "--a0", "50", "--da", "15", "--samples", "20", "--json")
    assert res.returncode == 0, res.stderr
    j = json.loads(res.stdout)
    assert not j["conditioning"]["applied"] and "measured no current" in j["conditioning"]["note"]
    assert j["checks_against"] == "the model's own trial"
    assert [(c["a0"], c["da"]) for c in j["consistency"]] == [(float(a), float(d)) for a, d in PAIRS]
    # in Δψ, the pair moved by 25° disagrees and the others agree (their V_f may or may not:
    # unconditioned, the model's V_f at 75/20 was 3.4 % from the truth on one processor, a
    # hair beyond its 20-draw interval, and within it on another)
    assert [abs(c["difference_deg"]) <= c["limit_deg"] for c in j["consistency"]] == [p != PAIRS[1] for p in PAIRS]
    assert not j["consistency"][1]["agrees"]
    # the same model, its covariance said to come from 4 segments: it bounds at most 3 of its
    # 13 unknowns' directions, so no pair has an interval that bounds anything
    data = json.loads(model.read_text())
    data["fit"]["param_log_cov"]["dof"] = 3
    short = tmp_path / "short.json"
    short.write_text(json.dumps(data))
    res = run_cli("levels", "--model", short, "--a0", "50,60", "--da", "15", "--samples", "20", "--json")
    assert res.returncode == 0, res.stderr
    j = json.loads(res.stdout)
    assert all(r["determined"] is False and "4 segments" in r["note"] for r in j["rows"] if r["settled"])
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
    holds the model's systematic 1 % (1 sd): ±1.96 % of V_f about the model's value, and Δψ's
    its 0.5°: ±0.98°, give or take the limit cycles' own numerical spread of the draws (about
    a tenth of a degree)."""
    import math

    from estimators.levels import DPSI_MODEL_SD_DEG, VF_MODEL_SD, table

    se = {k: abs(v) * 1e-6 for k, v in MEDUSA.to_dict().items() if v}
    row, = table(MEDUSA, [(45.0, 15.0)], se, samples=20, seed=1)
    lo, hi = row["v_f_ci"]
    assert math.isclose((hi - lo) / 2, 1.959964 * VF_MODEL_SD * row["v_f"], rel_tol=1e-3)
    assert math.isclose((lo + hi) / 2, row["v_f"], rel_tol=1e-4)
    dlo, dhi = row["delta_psi_deg_ci"]
    assert 1.959964 * DPSI_MODEL_SD_DEG <= (dhi - dlo) / 2 < 1.959964 * DPSI_MODEL_SD_DEG + 0.25


def test_the_draws_hold_an_unbounded_parameter_and_vary_the_rest_given_it():
    """A parameter whose log the fit leaves beyond MAX_LOG_SD is held at its value; the others
    are drawn from their distribution *given* it, not from their marginal one. A fit whose arm
    traded off against its yaw parameters was held there, and the marginal draws of the rest
    broke the trade-off: Δψ ±35-69° at the pairs its trial ran. The reference is a separate
    computation: the residual spread of m_u's log regressed on L's, over numpy's own
    multivariate normal samples of the same covariance."""
    import numpy as np

    from estimators.levels import MAX_LOG_SD, draw_params

    a, b, rho = 0.2, 4.0, 0.99
    assert b > MAX_LOG_SD
    C = [[a * a, rho * a * b], [rho * a * b, b * b]]
    draws = draw_params(MEDUSA, {"m_u": 1.0, "L": 1.0}, 4000, 5, {"names": ["m_u", "L"], "matrix": C})
    assert all(d.L == MEDUSA.L for d in draws)
    got = np.std(np.log([d.m_u / MEDUSA.m_u for d in draws]))
    xy = np.random.default_rng(9).multivariate_normal([0, 0], C, size=200_000)
    slope, icpt = np.polyfit(xy[:, 1], xy[:, 0], 1)
    ref = np.std(xy[:, 0] - slope * xy[:, 1] - icpt)
    assert got == pytest.approx(ref, rel=0.05)
    assert got < 0.2 * a  # the marginal spread would be a


def _calibrations(vehicle, pairs, half_deg=0.3, vf_rel=0.01, current_se=1e-4, course_off=0.0):
    """What a trial of `vehicle` calibrated at `pairs`, as `tested_calibrations` stores it:
    its noiseless limit cycles with intervals of the given widths."""
    out = []
    for a0, da in pairs:
        lc = limit_cycle(vehicle, a0, da, controller_rate=10.0)
        d, v = math.degrees(lc.delta_psi), lc.v_f
        out.append({"a0": a0, "da": da, "delta_psi_deg": d, "delta_psi_ci_deg": [d - half_deg, d + half_deg],
                    "v_f": v, "v_f_ci": [v * (1 - 1.96 * vf_rel), v * (1 + 1.96 * vf_rel)], "course_deg": d + course_off})
    return {"phases": out, "current": {"n": 0.01, "e": 0.0, "se_n": current_se, "se_e": current_se, "df": 100}}


def test_the_model_is_moved_to_what_its_trial_calibrated_and_narrowed_there():
    """The fitted model is MEDUSA; the vehicle the trial ran is MEDUSA with 25 % more yaw
    damping, which the fit's covariance allows (log sd 0.3). Given the trial's calibrations at
    two pairs, the model's Δψ there comes to within the calibrations' uncertainty of the
    truth's, and at a pair between them it moves toward the truth's too (the reference: the
    true vehicle's own limit cycles)."""
    import dataclasses

    from estimators.conditioning import DPSI_MODEL_SD_DEG, condition
    from estimators.levels import table

    true = dataclasses.replace(MEDUSA, N_r=MEDUSA.N_r * 1.25, N_rr=MEDUSA.N_rr * 1.25)
    names = ["m_u", "m_v", "N_r", "N_rr"]
    cov = {"names": names, "matrix": [[0.01 if i == j else 0.0 for j in range(4)] for i in range(4)]}
    cov["matrix"][2][2] = cov["matrix"][3][3] = 0.09
    se = {k: 1.0 for k in names}
    tested = [(45.0, 15.0), (70.0, 25.0)]
    c = condition(MEDUSA, se, cov, _calibrations(true, tested), 10.0)
    assert c.note is None
    for r, (a0, da) in zip(c.before, tested):
        truth = math.degrees(limit_cycle(true, a0, da, controller_rate=10.0).delta_psi)
        assert abs(r["model_deg"] - truth) > 1.0  # MEDUSA is that far off
        # within the calibration's uncertainty (its ±0.3° and the model's own 0.5°), and most of the way
        assert abs(r["conditioned_deg"] - truth) < 1.96 * math.hypot(0.3 / 1.96, DPSI_MODEL_SD_DEG)
        assert abs(r["conditioned_deg"] - truth) < 0.5 * abs(r["model_deg"] - truth)
    mid = (60.0, 20.0)
    truth = math.degrees(limit_cycle(true, *mid, controller_rate=10.0).delta_psi)
    before, = table(MEDUSA, [mid], se, 60, 0, 10.0, cov)
    after, = table(c.params, [mid], se, 60, 0, 10.0, c.log_cov)
    assert abs(after["delta_psi_deg"] - truth) < 0.5 * abs(before["delta_psi_deg"] - truth)
    width = lambda r: r["delta_psi_deg_ci"][1] - r["delta_psi_deg_ci"][0]  # noqa: E731
    assert width(after) < 0.5 * width(before)


def test_calibrations_that_disagree_with_the_model_leave_it_as_fitted_and_say_so():
    """A trial 20° away from anything the model's uncertainty allows is no evidence about this
    model (another vehicle, another controller): the model and its covariance stay the fit's,
    with a note; without a measured current the calibrations hold it, and nothing is done."""
    import dataclasses

    from estimators.conditioning import condition

    far = dataclasses.replace(MEDUSA, N_r=MEDUSA.N_r * 4, N_rr=MEDUSA.N_rr * 4, m_v=MEDUSA.m_v * 0.5)
    cov = {"names": ["m_u", "N_r"], "matrix": [[1e-4, 0.0], [0.0, 1e-4]]}
    se = {"m_u": 1.0, "N_r": 1.0}
    c = condition(MEDUSA, se, cov, _calibrations(far, [(45.0, 15.0)]), 10.0)
    assert c.params == MEDUSA and c.log_cov is cov and "disagrees" in c.note
    cals = _calibrations(MEDUSA, [(45.0, 15.0)])
    cals["current"] = None
    c = condition(MEDUSA, se, cov, cals, 10.0)
    assert c.params == MEDUSA and "measured no current" in c.note


def test_the_shared_current_correlates_every_phase_of_a_trial():
    """The current measured once moves every phase's drift alike: the covariance of two
    phases' Δψ and log V_f is the current's, J Σ Jᵀ. J is computed here by finite
    differences of the drift's geometry (the ground drift less the current, its course and
    speed), a separate computation from the analytic one in the code."""
    import numpy as np

    from estimators.conditioning import _observations

    cals = _calibrations(MEDUSA, [(45.0, 15.0), (70.0, 25.0)], current_se=0.002)
    pairs, y, R = _observations(cals)
    assert pairs == [(45.0, 15.0), (70.0, 25.0)]

    def outputs(dc):
        out = []
        for p in cals["phases"]:
            c, v = math.radians(p["course_deg"]), p["v_f"]
            vx, vy = v * math.cos(c) - dc[0], v * math.sin(c) - dc[1]  # a current error taken out of the drift
            out += [p["delta_psi_deg"] + math.degrees(math.atan2(vy, vx) - c), math.log(math.hypot(vx, vy))]
        return np.array(out)

    h = 1e-6
    J = np.column_stack([(outputs(np.eye(2)[k] * h) - outputs(-np.eye(2)[k] * h)) / (2 * h) for k in range(2)])
    from scipy import stats

    q = stats.t.ppf(0.975, 100) / stats.norm.ppf(0.975)
    shared = J @ np.diag([(q * 0.002) ** 2] * 2) @ J.T
    assert R[:2, 2:] == pytest.approx(shared[:2, 2:], rel=1e-4)
    assert np.all(np.linalg.eigvalsh(R) > 0)



def test_a_covariance_from_few_segments_has_no_more_directions_than_segments():
    """The premise of calling a model from too few segments UNDETERMINED: the cluster-robust
    covariance of k segments has rank at most k - 1 at a least-squares minimum (the segments'
    scores sum to zero there), whatever the number of unknowns (numpy's rank of it, for
    random Jacobians)."""
    import numpy as np

    from estimators.fit import _cluster_covariance

    rng = np.random.default_rng(4)
    for k, n in ((4, 13), (10, 13), (17, 13)):
        J = rng.normal(size=(k * 30, n))
        res = rng.normal(size=k * 30)
        res -= J @ np.linalg.lstsq(J, res, rcond=None)[0]  # the residuals at the minimum: J' r = 0
        assert np.linalg.matrix_rank(_cluster_covariance(J, res, k), tol=1e-9) == min(k - 1, n)


def test_fit_writes_no_model_file_that_the_other_commands_would_refuse():
    """A fit of a random vehicle's trial drove the arm L to 1.7e8 m; `fit -o` wrote it and
    `levels` refused the file (a parameter beyond 1e6 in SI is no vehicle's). The fit's
    result carries the reason as a warning, and `fit -o` refuses to write (exit 3), naming
    the parameter and the option that holds it."""
    import dataclasses

    from estimators.errors import TooLittleData
    from estimators.fit import check_loadable
    from sim.params import MAX_PARAM_MAGNITUDE

    check_loadable(MEDUSA)
    with pytest.raises(TooLittleData, match=r"drove L to 1\.7e\+08.*--arm"):
        check_loadable(dataclasses.replace(MEDUSA, L=1.7e8))
    assert 1.7e8 > MAX_PARAM_MAGNITUDE


@pytest.mark.parametrize("field, value, says", [("a0", "x", "a0 must be a finite number"),
                                                ("v_f_ci", [1.0], "v_f_ci must be [low, high]"),
                                                ("da", 250.0, "da is a command in % (0 to 100)")])
def test_a_damaged_stored_calibration_is_one_line_naming_its_field(tmp_path, field, value, says):
    """A model file is input like any log: a stored calibration with a field of the wrong kind
    was an internal error (ValueError, IndexError) in `levels`; now one line, exit 2."""
    phase = {"a0": 45.0, "da": 15.0, "delta_psi_deg": -64.3, "delta_psi_ci_deg": [-64.7, -63.9], "v_f": 0.065,
             "v_f_ci": [0.064, 0.066], "course_deg": -64.3}
    phase[field] = value
    model = tmp_path / "m.json"
    model.write_text(json.dumps({"params": MEDUSA.to_dict(), "tested_levels": [[45, 15]],
                                 "tested_calibrations": {"phases": [phase], "current": None}}))
    res = run_cli("levels", "--model", model, "--a0", "45", "--da", "15", "--samples", "0")
    assert res.returncode == 2 and says in res.stderr and f"phases[0].{field}" in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
