"""Shared fixtures: synthetic runs and the logs our writers make of them."""
import math
import subprocess
import sys

import pytest

from sim import MEDUSA, HomingLaw, Mission, NominalLaw, simulate
from sim.sensors import SensorConfig, sense

START_NS = 1_780_308_000_000_000_000
ORIGIN = (38.70, -9.20)


def run_cli(*args, cwd=None, timeout=600):
    return subprocess.run([sys.executable, "-m", "replay.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout)


@pytest.fixture(scope="session")
def homing_truth():
    """A 600 s homing run under a current, densely sampled (the truth our logs are made of)."""
    law = HomingLaw(66, 33, math.radians(-90), (0.0, 0.0))
    return simulate(MEDUSA, law, start=(-40.0, 30.0, 0.3), duration=600.0, current=(0.0, 0.02), output_rate=20.0)


@pytest.fixture(scope="session")
def incident_truth():
    law = Mission(NominalLaw(a_surge=50, waypoint=(0.0, 0.0)), 60.0, HomingLaw(66, 33, math.radians(-90), (0.0, 0.0)))
    return simulate(MEDUSA, law, start=(-60.0, 40.0, 0.0), duration=400.0, current=(0.01, 0.0), output_rate=20.0)


@pytest.fixture(scope="session")
def homing_sensed(homing_truth):
    return sense(homing_truth, SensorConfig(), seed=7)


@pytest.fixture(scope="session")
def homing_mcap(tmp_path_factory, homing_truth, homing_sensed):
    from replay.logs.writer import write_mission_mcap

    path = tmp_path_factory.mktemp("mcap") / "homing.mcap"
    write_mission_mcap(path, homing_sensed, START_NS, "medusa", ORIGIN, {"origin": list(ORIGIN), "target": [0, 0]}, 0.5)
    return path
