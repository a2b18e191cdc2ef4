"""Shared fixtures: synthetic runs and the logs our writers make of them."""
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from sim import MEDUSA, HomingLaw, Mission, NominalLaw, simulate
from sim.sensors import SensorConfig, sense


def _ctrl_c_as_in_a_terminal() -> None:
    """Tests send SIGINT to the processes they start, as Ctrl-C in a terminal would. A suite
    started in the background of a shell without job control (`nohup bash .ci/run &`)
    inherits SIGINT ignored, and every process it starts would too (an ignored signal stays
    ignored across exec): the batch, the viewer and `--serve` then never saw the signal and
    three tests timed out. A handled signal is reset to its default in a child, so Python's
    own handler here gives every child the terminal's disposition."""
    import signal

    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


_ctrl_c_as_in_a_terminal()


def pytest_sessionstart(session):
    """The project's own modules compiled to bytecode once, before pytest's workers start.
    Where PYTHONDONTWRITEBYTECODE is set (this machine sets it) no process writes .pyc, so
    every interpreter the suite starts (the CLI's, Dask's, a batch's children) compiled
    replay, estimators and sim from source again; compileall writes them whatever the flag
    says, and an interpreter still reads them. Up-to-date files are left as they are."""
    import compileall

    if hasattr(session.config, "workerinput"):
        return  # a worker: the controller has done it
    root = Path(__file__).resolve().parent.parent
    for package in ("replay", "estimators", "sim"):
        compileall.compile_dir(root / package, quiet=1)


def pytest_collection_modifyitems(items):
    """The slow tests first, the longest (`slow(SECONDS)`) before the others (a stable sort
    keeps the rest in file order): with xdist's worksteal, a worker that runs out takes the
    other's last tests, so the short ones at the end even the two out, and no long test is
    left to start when one worker is already idle."""

    def seconds(item):
        mark = item.get_closest_marker("slow")
        return 0.0 if mark is None else float(mark.args[0]) if mark.args else 10.0

    items.sort(key=lambda item: -seconds(item))


START_NS = 1_780_308_000_000_000_000
ORIGIN = (38.70, -9.20)


def free_port() -> int:
    """A TCP port free on loopback now."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def software_vulkan() -> bool:
    """Whether Mesa's software Vulkan driver is here: the bundled viewer renders with it."""
    import glob

    return bool(glob.glob("/usr/share/vulkan/icd.d/lvp_icd*.json"))


@__import__("contextlib").contextmanager
def virtual_screen(size: str = "640x400"):
    """An X server of its own (Xvfb) for a program that opens a window: yields its DISPLAY, or
    None without Xvfb or a software Vulkan driver. The server goes at the end, and with it the
    windows on it. A small screen: software rendering takes a core from the other worker."""
    import shutil
    import time

    if not shutil.which("Xvfb") or not software_vulkan():
        yield None
        return
    display = f":{free_port() % 400 + 300}"
    proc = subprocess.Popen(["Xvfb", display, "-screen", "0", f"{size}x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        yield display
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def run_cli(*args, cwd=None, timeout=600):
    """`auv-replay ARGS` as the console entry point runs it, with its stdout, stderr and exit
    code. In this test process (the suite's subprocess per call cost most of its time: an
    interpreter, the imports and numba's cache for each); AUV_REPLAY_TESTS_SUBPROCESS=1 runs
    each in a process of its own instead. Python's warnings behave as in a fresh process
    (shown, not raised as pytest's filter would), and the SIGTERM handler the entry point
    installs is put back."""
    argv = [str(a) for a in args]
    if os.environ.get("AUV_REPLAY_TESTS_SUBPROCESS") == "1":
        return subprocess.run([sys.executable, "-m", "replay.cli", *argv], capture_output=True, text=True, cwd=cwd,
                              timeout=timeout)
    return _run_in_process(argv, cwd)


def _run_in_process(argv, cwd):
    import contextlib
    import io
    import logging
    import signal
    import warnings

    from replay.cli import main

    out, err = io.StringIO(), io.StringIO()
    here, term = os.getcwd(), signal.getsignal(signal.SIGTERM)
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    code = 0
    try:
        if cwd is not None:
            os.chdir(cwd)
        with warnings.catch_warnings(), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            warnings.simplefilter("default")
            warnings.filterwarnings("ignore", category=ResourceWarning)
            try:
                main(argv)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        os.chdir(here)
        signal.signal(signal.SIGTERM, term)
        root.handlers[:] = handlers
        root.setLevel(level)
    return subprocess.CompletedProcess(["auv-replay", *argv], code, out.getvalue(), err.getvalue())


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


SAMPLES_DIR = Path(__file__).resolve().parents[1] / "sample_logs"


def same_math_as_the_samples() -> bool:
    """Whether this processor rounds sin, exp, atan2 ... as the one that made the bundled
    samples and the README's printed block did (sim.reproducibility)."""
    from sim.reproducibility import math_fingerprint

    return math_fingerprint() == (SAMPLES_DIR / "math-fingerprint.txt").read_text().strip()


NUMBER = re.compile(r"-?\d+(?:\.\d+)?")


def same_text_but_last_digits(got: str, want: str, units: int = 3, rel: float = 0.03) -> bool:
    """The same text, each number within `units` of its last printed digit or `rel` of
    itself: what another processor's rounding of the math functions can change."""
    if NUMBER.sub("#", got) != NUMBER.sub("#", want):
        return False
    for a, b in zip(NUMBER.findall(got), NUMBER.findall(want)):
        step = 10.0 ** -(len(b.split(".")[1]) if "." in b else 0)
        if abs(float(a) - float(b)) > max(units * step, rel * abs(float(b))):
            return False
    return True
