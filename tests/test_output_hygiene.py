"""Names that come from a log (topics, columns, files) are data: printed to a terminal with
their control characters and bidi overrides escaped, and drawn in a report as text, never
typeset as mathtext."""
import shutil
from pathlib import Path

import numpy as np
import pandas as pd

from tests.conftest import run_cli

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"


def test_terminal_escapes_in_names_are_shown_not_run(tmp_path):
    nasty = "\x1b]0;owned\x07\x1b[2Jheading\u202e"
    t = np.arange(40) * 0.5
    path = tmp_path / "log\x1b[1A.csv"
    pd.DataFrame({"t": t, "x": t, "y": t, nasty: t}).to_csv(path, index=False)
    res = run_cli("info", path, "--column", f"psi={nasty}")
    assert res.returncode == 0, res.stderr
    for stream in (res.stdout, res.stderr):
        assert "\x1b" not in stream and "\x07" not in stream and "\u202e" not in stream
    assert "\\x1b]0;owned\\x07" in res.stdout and "\\u202e" in res.stdout
    bad = run_cli("info", tmp_path / "no\x1b[2Jsuch.csv")
    assert bad.returncode == 2 and "\x1b" not in bad.stderr and "\\x1b[2J" in bad.stderr


def test_a_file_name_with_dollars_makes_its_pdf_report(tmp_path):
    log = tmp_path / "run_$1_$2 $\\frac{a}{b}$.mcap"
    shutil.copy(SAMPLES / "incident.mcap", log)
    pdf = tmp_path / "r.pdf"
    res = run_cli("replay", log, "--vehicle", "medusa", "--report", pdf, "--rrd", tmp_path / "r.rrd", "-q")
    assert res.returncode == 0, res.stderr
    assert pdf.read_bytes()[:5] == b"%PDF-"


def _incident_with_metadata(tmp_path, **scenario):
    import json

    from replay.logs.writer import MissionLogWriter

    path = tmp_path / "md.mcap"
    with MissionLogWriter(path) as w:
        w.metadata("auv_replay", {"scenario": json.dumps(scenario)})
        for k in range(100):
            t = 1_780_308_000_000_000_000 + k * 100_000_000
            w.odometry(t, 0.1 * k, 0.0, 0.0)
            w.thrusters(t, 50.0, 0.0)
    return path


def test_metadata_of_the_wrong_kind_is_refused_naming_the_field(tmp_path):
    for scenario, field in (({"origin": [float("nan"), 1.0]}, "'origin'"), ({"origin": "38.7,-9.2"}, "'origin'"),
                            ({"origin": [True, False]}, "'origin'")):
        res = run_cli("info", _incident_with_metadata(tmp_path, **scenario))
        assert res.returncode == 2 and field in res.stderr and "Traceback" not in res.stderr, res.stderr
    res = run_cli("replay", _incident_with_metadata(tmp_path, origin=[38.7, -9.2], target=[float("nan"), 0.0]),
                  "--rrd", tmp_path / "x.rrd")
    assert res.returncode == 2 and "'target'" in res.stderr, res.stderr


def test_a_model_file_with_booleans_or_deep_nesting_is_refused(tmp_path):
    import json

    from sim import MEDUSA

    p = tmp_path / "m.json"
    p.write_text(json.dumps({"params": {**MEDUSA.to_dict(), "K": True}}))
    res = run_cli("simulate", "--vehicle", p, "--duration", "10", "-o", tmp_path / "o.csv")
    assert res.returncode == 2 and "K" in res.stderr, res.stderr
    p.write_text("[" * 100_000 + "]" * 100_000)
    res = run_cli("simulate", "--vehicle", p, "--duration", "10", "-o", tmp_path / "o.csv")
    assert res.returncode == 2 and "nested" in res.stderr, res.stderr


def test_a_fifo_inside_a_bag_folder_is_refused_not_read_forever(tmp_path):
    import os

    for name in ("ros1", "ros2"):
        folder = tmp_path / name
        folder.mkdir()
        if name == "ros2":
            (folder / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  version: 5\n")
            os.mkfifo(folder / "bag_0.db3")
        else:
            os.mkfifo(folder / "run_0.bag")
        res = run_cli("info", folder, timeout=60)
        assert res.returncode == 2 and "not a regular file" in res.stderr, res.stderr


def test_a_huge_rosbag2_metadata_is_refused_at_once(tmp_path):
    import time

    folder = tmp_path / "bag"
    folder.mkdir()
    with open(folder / "metadata.yaml", "w") as f:
        f.write("rosbag2_bagfile_information:\n  version: 5\n  topics_with_message_count:\n")
        f.write("    - topic_metadata: {name: /t, type: std_msgs/msg/String, serialization_format: cdr}\n" * 80_000)
    t0 = time.monotonic()
    res = run_cli("info", folder)
    assert res.returncode == 2 and "metadata.yaml" in res.stderr and "MiB" in res.stderr, res.stderr
    assert time.monotonic() - t0 < 30


def test_report_text_escapes_html_and_bidi_overrides():
    from replay.report import _esc

    assert _esc("log\u202e<script>.mcap\x1b") == "log\\u202e&lt;script&gt;.mcap\\x1b"


def test_a_sweep_beyond_a_workers_memory_is_refused_before_work():
    import time

    t0 = time.monotonic()
    res = run_cli("sweep", "--vehicle", "medusa", "--n", "500", "--duration", "1e6", "-o", "/tmp/never.parquet")
    assert res.returncode == 2 and "GiB" in res.stderr and "--block" in res.stderr, res.stderr
    assert time.monotonic() - t0 < 30 and not Path("/tmp/never.parquet").exists()


def test_a_sweep_beyond_its_table_or_time_budget_is_refused_before_work(tmp_path):
    """Before: `--n 100000000` started, its table past this machine's memory, and `--n 1000000
    --duration 3000` was 40 minutes of work without a word. Now each is one line, at once,
    with the estimate and the way out; within the raised budget the same sweep runs."""
    import time

    t0 = time.monotonic()
    res = run_cli("sweep", "--vehicle", "medusa", "--n", "100000000", "-o", tmp_path / "a.parquet")
    assert res.returncode == 2 and "GiB" in res.stderr and "--seed" in res.stderr, res.stderr
    res = run_cli("sweep", "--vehicle", "medusa", "--n", "1000000", "--duration", "3000", "-o", tmp_path / "b.parquet")
    assert res.returncode == 2 and "simulated seconds" in res.stderr and "--max-simulated" in res.stderr, res.stderr
    assert time.monotonic() - t0 < 30 and not list(tmp_path.iterdir())
    args = ["sweep", "--vehicle", "medusa", "--n", "20", "--duration", "300", "--scheduler", "synchronous"]
    assert run_cli(*args, "--max-simulated", "5999", "-o", tmp_path / "c.parquet").returncode == 2
    assert run_cli(*args, "--max-simulated", "6000", "-o", tmp_path / "c.parquet").returncode == 0


def test_the_files_sha256_is_recorded_where_asked_and_only_there(tmp_path):
    """open_log hashes the log's files into attrs["sources"] by default (ingest, info and
    reports record it, and it matches hashlib's digest of the bytes); read with
    digests=False, as calibrate, fit and replay without a report read it, it records None."""
    import hashlib
    import json

    from replay.logs import read_log

    log = SAMPLES / "incident.mcap"
    want = hashlib.sha256(log.read_bytes()).hexdigest()
    assert read_log(log).attrs["sources"] == [{"path": str(log), "sha256": want}]
    assert read_log(log, digests=False).attrs["sources"] == [{"path": str(log), "sha256": None}]
    info = run_cli("info", log, "--json")
    assert info.returncode == 0 and json.loads(info.stdout)["files"][0]["sha256"] == want
    out = tmp_path / "t.parquet"
    assert run_cli("ingest", log, "-o", out).returncode == 0
    assert pd.read_parquet(out).attrs["sources"][0]["sha256"] == want
