"""Files that are not files, and outputs that would destroy the input (issue 10, parts 2 and 3).

Every case runs the real CLI in a subprocess with a time bound: a device or a FIFO once read
forever (or hung), and `ingest t.csv -o t.csv` once replaced the field log."""
import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = ROOT / "sample_logs"


def cli(*args, cwd, timeout=60):
    return subprocess.run([sys.executable, "-m", "replay.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout)


def digest(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture
def logs(tmp_path):
    shutil.copy(SAMPLES / "trial.csv", tmp_path / "trial.csv")
    shutil.copy(SAMPLES / "incident.mcap", tmp_path / "incident.mcap")
    return tmp_path


@pytest.mark.parametrize("make,cmd", [
    (lambda d: d / "trial.csv", ["ingest", "trial.csv", "-o", "trial.csv"]),
    (lambda d: (d / "link.csv").symlink_to(d / "trial.csv"), ["ingest", "trial.csv", "-o", "link.csv"]),
    (lambda d: os.link(d / "trial.csv", d / "hard.csv"), ["ingest", "trial.csv", "-o", "hard.csv"]),
    (lambda d: shutil.copy(d / "incident.mcap", d / "mission.rrd"), ["replay", "mission.rrd"]),
    (lambda d: (d / "m.json").symlink_to(d / "incident.mcap"), ["fit", "incident.mcap", "-o", "m.json"]),
])
def test_an_output_onto_an_input_is_refused_before_any_work(logs, make, cmd):
    make(logs)
    before = {p.name: digest(p) for p in logs.iterdir() if p.is_file()}
    res = cli(*cmd, cwd=logs)
    assert res.returncode == 2, res.stderr
    assert "would be overwritten" in res.stderr and "Traceback" not in res.stderr
    assert {p.name: digest(p) for p in logs.iterdir() if p.is_file()} == before
    assert not any(p.name.endswith(".part") for p in logs.iterdir())


@pytest.mark.parametrize("device", ["/dev/zero", "/dev/urandom", "/dev/null"])
def test_a_device_is_not_a_log(tmp_path, device):
    if not Path(device).exists():
        pytest.skip(f"{device} is not on this machine")
    res = cli("info", device, cwd=tmp_path, timeout=30)
    assert res.returncode == 2 and "not a regular file" in res.stderr, res.stderr


def test_a_device_named_like_a_log_is_refused_and_the_process_exits(tmp_path):
    (tmp_path / "zero.mcap").symlink_to("/dev/zero")
    (tmp_path / "rand.bag").symlink_to("/dev/urandom")
    for name in ("zero.mcap", "rand.bag"):
        res = cli("info", name, cwd=tmp_path, timeout=30)  # once: 10.5 GB after 60 s, or never exited
        assert res.returncode == 2 and "not a regular file" in res.stderr, res.stderr


def test_a_fifo_is_refused_without_hanging(tmp_path):
    fifo = tmp_path / "log.csv"
    os.mkfifo(fifo)
    res = cli("calibrate", fifo, cwd=tmp_path, timeout=30)
    assert res.returncode == 2 and "not a regular file" in res.stderr, res.stderr
