"""No input, however malformed, raises anything but our own error type; the CLI turns it into
one line and exit code 2 and leaves no output file behind."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from replay.errors import AuvReplayError
from replay.logs import open_log
from tests.conftest import run_cli


def attempt(path):
    try:
        res = open_log(path)
    except AuvReplayError:
        return None
    assert len(res.table) > 0
    assert list(res.table.columns)[0] == "t" and np.all(np.diff(res.table.t) > 0)
    return res


CSV_CELLS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**20, 10**20),
                      st.text(max_size=6), st.just(""), st.just("2026-06-01T10:00:00Z"))


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(header=st.lists(st.sampled_from(["t", "time", "x", "y", "lat", "lon", "heading", "psi", "port", "a_s", "junk",
                                        "Heading [deg]", "t"]), min_size=1, max_size=7),
       rows=st.lists(st.lists(CSV_CELLS, min_size=0, max_size=8), max_size=25),
       sep=st.sampled_from([",", ";", "\t"]))
def test_malformed_csv_raises_only_our_error(tmp_path_factory, header, rows, sep):
    path = tmp_path_factory.mktemp("fuzz") / "f.csv"
    lines = [sep.join(header)] + [sep.join(str(c) for c in r) for r in rows]
    path.write_text("\n".join(lines))
    attempt(path)


@pytest.fixture(scope="module")
def mcap_bytes(homing_mcap):
    return homing_mcap.read_bytes()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.floats(0.0, 1.0), flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(1, 255)), max_size=12))
def test_damaged_mcap_raises_only_our_error(tmp_path_factory, mcap_bytes, cut, flips):
    data = bytearray(mcap_bytes[: max(0, int(len(mcap_bytes) * cut))])
    for where, xor in flips:
        if data:
            data[min(len(data) - 1, int(where * len(data)))] ^= xor
    path = tmp_path_factory.mktemp("fuzz") / "f.mcap"
    path.write_bytes(bytes(data))
    attempt(path)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(blob=st.binary(max_size=400))
def test_random_bytes_as_any_format_raise_only_our_error(tmp_path_factory, blob):
    folder = tmp_path_factory.mktemp("fuzz")
    for name, prefix in (("a.mcap", b"\x89MCAP0\r\n"), ("b.bag", b"#ROSBAG V2.0\n"), ("c.csv", b"")):
        path = folder / name
        path.write_bytes(prefix + blob)
        attempt(path)


def test_cli_unknown_format(tmp_path):
    p = tmp_path / "log.xyz"
    p.write_text("hello")
    res = run_cli("info", p)
    assert res.returncode == 2 and "unknown log format" in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_cli_missing_file(tmp_path):
    res = run_cli("info", tmp_path / "nope.mcap")
    assert res.returncode == 2 and "no such file" in res.stderr


def test_cli_ingest_failure_leaves_no_output(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("when,speed\n1,2\n")
    out = tmp_path / "out.parquet"
    res = run_cli("ingest", bad, "-o", out)
    assert res.returncode == 2 and "--column" in res.stderr and not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]


def test_cli_ingest_writes_parquet_with_attrs(tmp_path, homing_mcap):
    import pandas as pd

    out = tmp_path / "out.parquet"
    res = run_cli("ingest", homing_mcap, "-o", out)
    assert res.returncode == 0, res.stderr
    df = pd.read_parquet(out)
    assert list(df.columns) == ["t", "x", "y", "psi", "r", "a_p", "a_s", "lat", "lon"]
    assert df.attrs.get("roles", {}).get("x") == "/medusa/odom"


def test_cli_info_reports_streams_roles_and_damage(tmp_path, homing_mcap):
    res = run_cli("info", homing_mcap)
    assert res.returncode == 0, res.stderr
    assert "/medusa/odom" in res.stdout and "position, heading" in res.stdout and "intact" in res.stdout
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(homing_mcap.read_bytes()[: int(homing_mcap.stat().st_size * 0.5)])
    res = run_cli("info", cut, "--json")
    assert res.returncode == 0
    import json

    data = json.loads(res.stdout)
    assert data["status"] == "damaged, recovered" and "recovered" in data["recovery"]
    assert 0.4 * 600 < data["duration_s"] < 0.6 * 600
