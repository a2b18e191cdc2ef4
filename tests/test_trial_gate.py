"""What calibrate refuses: logs that are no spiral trial get exit 3 and a reason of that kind,
never a value to load onboard; a trial without a measured current says how far the current
it could not measure can move Δψ."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from estimators.calibrate import NotATrial, calibrate
from estimators.errors import TooLittleData
from replay.errors import AuvReplayError
from replay.logs import Overrides, open_log
from tests.conftest import run_cli

REALWORLD = Path(__file__).resolve().parents[1].parent / "shared" / "realworld"
SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"


def _navigation_logs():
    if not REALWORLD.is_dir():
        return []
    out = []
    for p in sorted(REALWORLD.rglob("*")):
        if "mcap-conformance" in p.parts or "fxschema" in p.parts or p.name in ("README.md",) or p.suffix == ".yaml":
            continue
        if p.is_file() and p.parent.name in ("rosbag2_test", "tf_example", "rosbag2_test.flip1", "rosbag2_test.trunc50",
                                             "nav2_turtlebot_db3_zstd_file", "nav2_turtlebot_db3_zstd_message",
                                             "tilt_laser_split") or (p.is_file() and p.suffix == ".db3"):
            continue
        if p.is_dir() and not ((p / "metadata.yaml").is_file() or any(p.glob("*.db3")) or any(p.glob("*.bag"))):
            continue
        if p.is_dir() and p.name == "damaged":
            continue
        out.append(p)
    return out


@pytest.mark.slow
@pytest.mark.skipif(not REALWORLD.is_dir(), reason="../shared/realworld is absent")
def test_no_real_log_that_is_not_a_trial_gets_a_value_to_load():
    tried = refused = 0
    for p in _navigation_logs():
        try:
            df = open_log(p).table
        except AuvReplayError:
            continue  # no navigation in it at all: refused at ingest (exit 2)
        tried += 1
        with pytest.raises(TooLittleData) as exc:
            calibrate(df)
        assert "trial" in str(exc.value) or "spiral" in str(exc.value), (p, str(exc.value))
        refused += 1
    assert tried >= 30 and refused == tried


@pytest.mark.skipif(not REALWORLD.is_dir(), reason="../shared/realworld is absent")
def test_the_stationary_ardusub_rov_is_refused_as_no_trial():
    path = REALWORLD / "csv" / "ardusub_tlog_LOCAL_POSITION_NED+ATTITUDE.csv"
    res = run_cli("calibrate", path, "--column", "x=LOCAL_POSITION_NED.x", "--column", "y=LOCAL_POSITION_NED.y",
                  "--column", "psi=ATTITUDE.yaw", "--column", "r=ATTITUDE.yawspeed")
    assert res.returncode == 3 and "not a spiral trial" in res.stderr and res.stdout == ""
    assert "load this onboard" not in res.stdout


def test_a_still_vehicle_with_a_noisy_compass_is_no_trial():
    rng = np.random.default_rng(1)
    t = np.arange(0, 600, 0.1)
    df = pd.DataFrame({"t": t, "x": rng.normal(0, 0.5, t.size), "y": rng.normal(0, 0.5, t.size),
                       "psi": 1.0 + np.cumsum(rng.normal(0, 0.002, t.size)) + rng.normal(0, 0.02, t.size)})
    with pytest.raises(NotATrial, match="not a spiral trial"):
        calibrate(df)


def test_a_trial_without_a_current_phase_bounds_what_a_current_can_do():
    res = run_cli("calibrate", SAMPLES / "trial.csv", "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["current"] is None
    per_cm = out["unmeasured_current_deg_per_cm_s"]
    assert per_cm == pytest.approx(math.degrees(math.atan(0.01 / out["v_f"])))  # 1 cm/s across V_f
    assert 5.0 < per_cm < 15.0  # V_f of about 6.5 cm/s: one cm/s is worth about 9°
    text = run_cli("calibrate", SAMPLES / "trial.csv").stdout
    assert "load this onboard if the trial had no current" in text and f"±{per_cm:.1f}°" in text
