"""The post-incident replay end to end, on incidents our simulator writes: the numbers, the
Rerun recording (read back without a viewer) and bad input."""
import json
import math
import re

import numpy as np
import pytest
from rerun.chunk import RrdReader

from tests.conftest import run_cli

SAMPLES = __import__("pathlib").Path(__file__).resolve().parent.parent / "sample_logs"

CURRENT_E = 0.02
ONBOARD_DPSI = -90.0


@pytest.fixture(scope="module")
def incident(tmp_path_factory):
    """MEDUSA transits toward the target, loses starboard at 60 s, and homes under a current."""
    path = tmp_path_factory.mktemp("incident") / "incident.mcap"
    res = run_cli("simulate", "--target-ned", "0,0", "--start", "-60,40,0", "--fault-at", "60", "--dpsi", ONBOARD_DPSI,
                  "--current", f"0,{CURRENT_E}", "--duration", "1500", "--seed", "4", "-o", path)
    assert res.returncode == 0, res.stderr
    return path


@pytest.fixture(scope="module")
def replayed(incident):
    rrd = incident.with_suffix(".rrd")
    res = run_cli("replay", incident, "--json", "--what-if", "current=0,0", "--rrd", rrd, "--report",
                  incident.with_suffix(".html"))
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout), rrd, res.stderr


def test_replay_json_has_the_documented_keys(replayed):
    out, _, _ = replayed
    assert {"fault_s", "target", "controller", "model", "logged", "predicted", "open_loop", "position_rmse_m",
            "what_if", "explanations"} <= set(out)
    for run in ("logged", "predicted", "open_loop"):
        assert set(out[run]) == {"time_to_radius_s", "closest_approach_m", "final_radius_m", "last_switch_s",
                                 "switches", "distance_m", "switches_to_radius"}
        assert out[run]["switches_to_radius"] <= out[run]["switches"]
    assert set(out["target"]) == {"n", "e", "lat", "lon"} and set(out["controller"]) == {"a0", "da", "dpsi_deg", "rate_hz"}


def test_the_switches_on_the_way_in_are_those_up_to_the_first_row_inside_the_radius():
    """A straight run at 1 m/s from 30 m out reaches 10 m at t = 20 s: of switches at 5, 19.5,
    20, 20.5 and 40 s, three are on the way in (the one at the arrival row counts); a run that
    never arrives has no such count."""
    from replay.pipeline import run_metrics

    t = np.arange(0.0, 50.0, 0.5)
    x = 30.0 - t
    sw = np.array([5.0, 19.5, 20.0, 20.5, 40.0])
    met = run_metrics(t, x, np.zeros_like(t), np.zeros_like(t), (0.0, 0.0), 10.0, sw)
    assert met.time_to_radius_s == 20.0 and met.switches == 5 and met.switches_to_radius == 3
    never = run_metrics(t, x + 100.0, np.zeros_like(t), np.zeros_like(t), (0.0, 0.0), 10.0, sw)
    assert never.time_to_radius_s is None and never.switches_to_radius is None


def test_the_fault_and_the_onboard_controller_are_found(replayed):
    out, _, _ = replayed
    assert out["fault_s"] == pytest.approx(60.0, abs=0.2)
    assert out["controller"]["a0"] == 66 and out["controller"]["da"] == 33
    assert out["controller"]["dpsi_deg"] == pytest.approx(ONBOARD_DPSI, abs=2.0)


def test_the_fitted_model_predicts_the_homing(replayed):
    out, _, _ = replayed
    lg, pr = out["logged"], out["predicted"]
    assert lg["time_to_radius_s"] is not None
    assert pr["time_to_radius_s"] == pytest.approx(lg["time_to_radius_s"], rel=0.10)
    assert pr["final_radius_m"] == pytest.approx(lg["final_radius_m"], rel=0.25)
    cur = out["model"]["current"]
    assert cur["n"] == pytest.approx(0.0, abs=0.005) and cur["e"] == pytest.approx(CURRENT_E, abs=0.005)


def test_explanations_name_the_current_and_the_wrong_offset(replayed):
    out, _, _ = replayed
    import re

    text = " ".join(out["explanations"])
    toward = re.search(r"current estimated at [\d.]+ cm/s toward (\d+)°", text)
    assert toward and abs(int(toward.group(1)) - 90) <= 15  # the current sets East
    assert "off by" in text  # -90 deg onboard against about -49 deg for a0 = 66


def test_what_ifs_are_extra_predicted_runs(replayed):
    out, _, _ = replayed
    labels = [w["label"] for w in out["what_if"]]
    assert any("current" in lbl for lbl in labels) and any("model's own" in lbl for lbl in labels)
    no_current = next(w for w in out["what_if"] if "current" in w)
    assert no_current["time_to_radius_s"] <= out["predicted"]["time_to_radius_s"] * 1.05


def rows(rrd, entity, component):
    reader = RrdReader(str(rrd))
    return sum(c.num_rows for c in reader.stream().filter(content=entity, components=component))


def test_the_recording_holds_every_entity_with_its_rows(replayed, incident):
    out, rrd, _ = replayed
    from replay.logs import read_log

    df = read_log(incident)
    n_after = int(np.count_nonzero(df.t >= out["fault_s"]))
    n_before = int(np.count_nonzero((df.t < out["fault_s"]) & np.isfinite(df.x) & np.isfinite(df.y)))
    # the whole log is on the timeline: the transit before the fault too (negative since_fault)
    assert rows(rrd, "/map/logged/vehicle", "Points2D:positions") == n_after + n_before
    assert rows(rrd, "/series/distance/logged", "Scalars:scalars") == n_after
    assert rows(rrd, "/series/distance/logged_transit", "Scalars:scalars") == n_before > 0
    n_pred = rows(rrd, "/map/predicted/vehicle", "Points2D:positions")
    # the prediction is sampled at the log's rate (the log also has rows at its command switches)
    span = float(df.t.iloc[-1]) - out["fault_s"]
    assert abs(n_pred - span / float(np.median(np.diff(df.t)))) <= 2
    for entity, comp in (("/map/open_loop/vehicle", "Points2D:positions"), ("/map/what_if/0/vehicle", "Points2D:positions"),
                         ("/series/u/predicted", "Scalars:scalars"), ("/series/commands/logged", "Scalars:scalars"),
                         ("/series/commands/open_loop", "Scalars:scalars"), ("/series/psi/logged", "Scalars:scalars"),
                         ("/series/position_error/closed_loop", "Scalars:scalars")):
        assert rows(rrd, entity, comp) > 0.9 * n_after, entity
    assert rows(rrd, "/map/switches", "Points2D:positions") == 1  # one static batch of all switch points
    assert rows(rrd, "/map/target", "Points2D:positions") == 1 and rows(rrd, "/map/radius", "LineStrips2D:strips") == 1
    assert rows(rrd, "/map/current", "Arrows2D:vectors") == 1
    assert rows(rrd, "/phases", "TextLog:text") >= 2


def test_progress_goes_to_stderr_and_quiet_silences_it(replayed, incident, tmp_path):
    _, _, stderr = replayed
    assert "ingesting" in stderr and "fitting" in stderr and "rendering" in stderr
    res = run_cli("-q", "replay", incident, "--vehicle", "medusa", "--rrd", tmp_path / "q.rrd")
    assert res.returncode == 0 and res.stderr == "" and "why:" in res.stdout


def test_a_log_without_a_fault_says_what_it_saw(tmp_path):
    log = tmp_path / "spiral.mcap"
    assert run_cli("simulate", "--target-ned", "0,0", "--duration", "200", "-o", log).returncode == 0
    res = run_cli("replay", log, "--rrd", tmp_path / "x.rrd")
    assert res.returncode == 2 and "no fault found" in res.stderr and "--fault-at" in res.stderr
    assert "33" in res.stderr and "99" in res.stderr  # what it saw: port switching between the two levels
    assert not (tmp_path / "x.rrd").exists()


@pytest.mark.parametrize("args, message", [
    (["--target", "north"], "--target"),
    (["--target-ned", "1"], "--target-ned"),
    (["--what-if", "speed=3"], "--what-if"),
])
def test_bad_replay_options(incident, tmp_path, args, message):
    res = run_cli("replay", incident, *args, "--rrd", tmp_path / "x.rrd")
    assert res.returncode == 2 and message in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.rrd").exists()


def test_a_model_file_of_the_wrong_shape(incident, tmp_path):
    model = tmp_path / "m.json"
    model.write_text(json.dumps({"params": {"L": 0.25, "m_u": 37}}))
    res = run_cli("replay", incident, "--model", model, "--rrd", tmp_path / "x.rrd")
    assert res.returncode == 2 and "lacks parameter" in res.stderr and not (tmp_path / "x.rrd").exists()


def test_distance_travelled_from_a_noisy_log_matches_the_true_path():
    # GPS noise makes a fix-to-fix path longer than the real one (the sample incident read
    # 16 % long against its own prediction); measured the same way, the noisy log and the
    # noiseless truth agree within a few percent, and both are close to the true length.
    from replay.pipeline import run_metrics
    from sim import MEDUSA, HomingLaw, simulate
    from tests.test_estimators import as_logged

    truth = simulate(MEDUSA, HomingLaw(66, 33, math.radians(-90), (0.0, 0.0)), start=(-20.0, 20.0, 0.0),
                     duration=1200.0, current=(0.0, 0.02), output_rate=10.0)
    true_length = float(np.sum(np.hypot(np.diff(truth.x), np.diff(truth.y))))
    log = as_logged(truth, seed=2)
    t = np.arange(log.t.iloc[0], log.t.iloc[-1], 0.1)
    x, y = np.interp(t, log.t, log.x), np.interp(t, log.t, log.y)
    none = np.array([])
    logged = run_metrics(t, x, y, 0 * t, (0.0, 0.0), 10.0, none, smooth_dt=0.1).distance_m
    model = run_metrics(truth.t.to_numpy(), truth.x.to_numpy(), truth.y.to_numpy(), truth.a_p.to_numpy(), (0.0, 0.0),
                        10.0, none, smooth_dt=0.1).distance_m
    assert logged == pytest.approx(model, rel=0.05)
    assert logged == pytest.approx(true_length, rel=0.05) and model == pytest.approx(true_length, rel=0.06)


def test_a_live_viewer_receives_what_the_file_holds(tmp_path):
    """A real gRPC server (the bundled `rerun`, saving what it receives) on a free loopback
    port; `replay --connect` to it. Before: the live sink got a 1.1 KiB recording with no
    timeline ("No data available")."""
    import os
    import signal
    import socket
    import subprocess
    import sys
    import time
    import warnings
    from pathlib import Path

    from rerun.error_utils import RerunWarning

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    live = tmp_path / "live.rrd"
    rerun = Path(sys.executable).parent / "rerun"
    srv = subprocess.Popen([str(rerun), "--port", str(port), "--bind", "127.0.0.1", "--save", str(live)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(100):  # until it listens
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        res = run_cli("replay", SAMPLES / "incident.mcap", "--vehicle", "medusa", "--rrd", tmp_path / "file.rrd",
                      "--connect", f"rerun+http://127.0.0.1:{port}/proxy")
        assert res.returncode == 0, res.stderr
        time.sleep(2.0)
    finally:
        srv.send_signal(signal.SIGINT)
        srv.wait(timeout=30)
    assert live.exists() and live.stat().st_size > 1_000_000
    for entity, comp in (("/map/logged/vehicle", "Points2D:positions"), ("/map/predicted/vehicle", "Points2D:positions"),
                         ("/series/distance/logged", "Scalars:scalars"), ("/series/psi/predicted", "Scalars:scalars"),
                         ("/explanations", "TextDocument:text"), ("/phases", "TextLog:text")):
        n_file = rows(tmp_path / "file.rrd", entity, comp)
        with warnings.catch_warnings():  # the server's own file, stopped by Ctrl-C, has no footer
            warnings.simplefilter("ignore", RerunWarning)
            n_live = rows(live, entity, comp)
        assert n_file > 0 and n_live == n_file, entity
    assert not os.path.exists(tmp_path / "live.rrd.part")


def test_connecting_to_nothing_is_one_line_before_the_work(tmp_path):
    """Before: exit 0 after 12 s, with three raw SDK lines."""
    res = run_cli("replay", SAMPLES / "incident.mcap", "--rrd", tmp_path / "x.rrd", "--connect",
                  "rerun+http://127.0.0.1:1/proxy")
    assert res.returncode == 2 and "no viewer is listening" in res.stderr
    assert "ingesting" not in res.stderr and not (tmp_path / "x.rrd").exists()


def views(rrd):
    """(class, origin, name) of every view in the recording's default blueprint."""
    reader = RrdReader(str(rrd))
    out = []
    for c in reader.stream(store=reader.blueprints()[0]).to_chunks():
        p = str(c.entity_path)
        if p.startswith("/view/") and p.count("/") == 2:
            rb = c.to_record_batch()
            col = lambda n: rb.column(n).to_pylist()[-1][0] if n in rb.schema.names else None  # noqa: E731
            out.append((col("ViewBlueprint:class_identifier"), col("ViewBlueprint:space_origin"),
                        col("ViewBlueprint:display_name")))
    return out


def test_the_default_view_shows_what_an_engineer_reads(replayed):
    out, rrd, _ = replayed
    v = views(rrd)
    kinds = {(k, o) for k, o, _ in v}
    assert ("TextDocument", "explanations") in kinds  # before: the explanations were in no view
    assert ("TextLog", "phases") in kinds
    assert ("2D", "map") in kinds and ("Map", "geo") in kinds  # the metric map, and tiles beside it
    series = {o: n for k, o, n in v if k == "TimeSeries"}
    assert {"series/distance", "series/psi", "series/commands", "series/r"} <= set(series)
    assert all("[" in n for n in series.values()), series  # every plot names its unit
    assert "not logged" in series["series/u"]  # no DVL in this log: said, not an unexplained gap
    # the heading series: logged and predicted, in compass degrees
    psi = rows(rrd, "/series/psi/logged", "Scalars:scalars")
    assert psi > 0 and rows(rrd, "/series/psi/predicted", "Scalars:scalars") > 0


def test_the_timeline_covers_the_transit_before_the_fault(replayed):
    out, rrd, _ = replayed
    reader = RrdReader(str(rrd))
    t_min = min(float(np.min(c.to_record_batch().column("since_fault").to_numpy().astype("int64"))) / 1e9
                for c in reader.stream().filter(content="/map/logged/vehicle").to_chunks() if not c.is_static)
    assert t_min < -50.0  # the fault is at 60 s into the log: its transit is on the same timeline, negative


def test_the_geographic_map_places_the_target_at_its_latitude_and_longitude(replayed):
    out, rrd, _ = replayed
    reader = RrdReader(str(rrd))
    ch = [c for c in reader.stream().filter(content="/geo/target").to_chunks()]
    ll = ch[0].to_record_batch().column("GeoPoints:positions").to_pylist()[0][0]
    assert ll == pytest.approx([out["target"]["lat"], out["target"]["lon"]], abs=1e-9)
    assert rows(rrd, "/geo/logged/vehicle", "GeoPoints:positions") == rows(rrd, "/series/distance/logged",
                                                                          "Scalars:scalars")


class _Refs(__import__("html.parser").parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs, self.tags, self.text = [], [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        self.refs += [v for k, v in attrs if k in ("src", "href", "xlink:href", "data") and v]

    def handle_data(self, data):
        self.text.append(data)


def test_the_html_report_is_self_contained_and_says_what_the_json_says(replayed, incident):
    import hashlib

    out, rrd, _ = replayed
    page = incident.with_suffix(".html").read_text(encoding="utf-8")
    p = _Refs()
    p.feed(page)
    assert "script" not in p.tags and "link" not in p.tags and "iframe" not in p.tags
    assert all(r.startswith("#") for r in p.refs), p.refs  # no external request: only in-page references
    assert "@import" not in page and "url(http" not in page
    assert p.tags.count("svg") == 2  # the map, and distance and heading over time
    text = " ".join(" ".join(p.text).split())
    assert hashlib.sha256(incident.read_bytes()).hexdigest() in text
    lg, pr = out["logged"], out["predicted"]
    assert f"time to 10 m {lg['time_to_radius_s']:.0f} s {pr['time_to_radius_s']:.0f} s" in text
    for e in out["explanations"]:
        assert " ".join(e.split()) in text
    from replay.logs import read_log

    start = read_log(incident).attrs["start_utc_ns"]
    assert np.datetime_as_string(np.datetime64(start, "ns"), unit="s") in text  # the log's UTC span
    assert "m_u" in text and "N_rr" in text  # the model's parameters, with their uncertainty
    assert "standard error" in text


def test_a_pdf_report_and_the_same_bytes_on_a_second_run(incident, tmp_path):
    a, b = tmp_path / "a" / "r.pdf", tmp_path / "b" / "r.pdf"
    for path in (a, b):  # the same command (it is in the report), from two folders
        path.parent.mkdir()
        res = run_cli("replay", incident, "--vehicle", "medusa", "--rrd", "x.rrd", "--report", "r.pdf", "-q",
                      cwd=path.parent)
        assert res.returncode == 0, res.stderr
        assert "wrote r.pdf" in res.stdout
    data = a.read_bytes()
    assert data.startswith(b"%PDF-") and data.rstrip().endswith(b"%%EOF")
    assert data.count(b"/Type /Page\n") + data.count(b"/Type /Page ") + data.count(b"/Type /Page>") >= 2
    assert b.read_bytes() == data  # no creation date, nothing that changes between runs
    assert not list(tmp_path.glob("*/.*.part"))
    _the_pdf_opens_on_the_map_in_one_page_size(a)


def _the_pdf_opens_on_the_map_in_one_page_size(path):
    """Before: page 1 had no picture, the pages mixed A4 portrait with two landscape sizes, the
    table printed "Δψ≙" (monospace set the combining hat apart) and the SHA-256 ran off the page."""
    import logging

    pypdf = pytest.importorskip("pypdf")
    logging.getLogger("pypdf").setLevel(logging.ERROR)
    pages = pypdf.PdfReader(str(path)).pages
    assert {(round(float(p.mediabox.width)), round(float(p.mediabox.height))) for p in pages} == {(595, 842)}  # A4
    first = pages[0].extract_text()
    assert "after the fault (enlarged)" in first and "the whole log" in first and "Summary" in first
    assert "Δψ̂" in first and "\ufffd" not in first  # the glyphs are embedded (TrueType), hat and all


def test_a_pdf_table_is_set_to_the_page_width():
    from replay.pdf import A4, _MARGIN, table_layout

    sha = "da1c2acc4034698f9408cead0c41556ca444954a5b0410165d86b30700d6f477"
    path = "/data/campaign/2026-06-01/vehicle-b/incident-after-the-storm-with-a-long-name.mcap"
    width = (A4[0] - 2 * _MARGIN) * 72
    widths, gap, rows = table_layout(["file", "bytes", "SHA-256"], [[path, "1,742,379", sha]], width)
    assert sum(widths) + gap * (len(widths) - 1) <= width + 1e-6
    # nothing is lost in the wrapping: each cell's lines are the cell
    assert "".join(rows[1][2]) == sha and " ".join(rows[1][0]).replace(" ", "") == path.replace(" ", "")
    assert len(rows[1][2]) >= 1 and rows[1][1] == ["1,742,379"]


@pytest.mark.parametrize("name", ["report.txt", "no_such_dir/report.html"])
def test_a_bad_report_path_is_refused_before_any_work(incident, tmp_path, name):
    rrd = tmp_path / "x.rrd"
    res = run_cli("replay", incident, "--vehicle", "medusa", "--rrd", rrd, "--report", tmp_path / name)
    assert res.returncode == 2 and "--report" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert "Traceback" not in res.stderr and not rrd.exists()


def test_serve_listens_on_loopback_only_and_stops_on_ctrl_c(tmp_path):
    """Before: the SDK's serve bound 0.0.0.0:9090 and its gRPC port was gone."""
    import signal
    import socket
    import subprocess
    import sys
    import urllib.request

    ports = two_free_ports()
    rrd = tmp_path / "served.rrd"
    proc = subprocess.Popen([sys.executable, "-m", "replay.cli", "replay", str(SAMPLES / "incident.mcap"), "--vehicle",
                             "medusa", "--rrd", str(rrd), "--serve", "--grpc-port", str(ports[0]), "--web-port",
                             str(ports[1]), "-q"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
        assert "serving" in line and f"http://127.0.0.1:{ports[1]}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{ports[0]}" in line
        listening = set()
        with open("/proc/net/tcp") as f:
            for row in f.read().splitlines()[1:]:
                local, state = row.split()[1], row.split()[3]
                if state == "0A":  # LISTEN
                    addr, port = local.split(":")
                    listening.add((addr, int(port, 16)))
        for p in ports:
            assert ("0100007F", p) in listening and ("00000000", p) not in listening  # 127.0.0.1 only
        page = urllib.request.urlopen(f"http://127.0.0.1:{ports[1]}/", timeout=10).read()
        assert b"<html" in page.lower()
        # no request beyond this machine (the page rerun sends asks Google for a font)
        assert b"fonts.googleapis" not in page and b"fonts.gstatic" not in page
        # no tag loads anything from elsewhere (a script the page adds only on app.rerun.io aside)
        assert not re.findall(rb"""<(?:link|script|img)\b[^>]*(?:src|href)\s*=\s*["']https?://""", page), page[:2000]
        # the viewer's own code comes through the same port, whole
        scripts = re.findall(rb"""["'](\.?/?[\w./-]+\.(?:js|wasm))["']""", page)
        assert scripts, page[:2000]
        for name in scripts[:3]:
            url = f"http://127.0.0.1:{ports[1]}/" + name.decode().lstrip("./")
            with urllib.request.urlopen(url, timeout=30) as r:
                assert r.status == 200 and len(r.read()) > 1000
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    for p in ports:  # the server is gone with it
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", p), timeout=1).close()
    assert rrd.stat().st_size > 100_000


def two_free_ports() -> list[int]:
    from tests.conftest import free_port

    ports = [free_port()]
    while len(ports) < 2:
        p = free_port()
        if p != ports[0]:
            ports.append(p)
    return ports


def test_a_killed_serve_takes_its_server_with_it(tmp_path):
    """SIGKILL leaves auv-replay no chance to stop the rerun server it started; the server is
    told by the kernel (PR_SET_PDEATHSIG) and goes too. Before, it served on, at 75 % of a core."""
    import socket
    import subprocess
    import sys
    import time

    ports = two_free_ports()
    proc = subprocess.Popen([sys.executable, "-m", "replay.cli", "replay", str(SAMPLES / "incident.mcap"), "--vehicle",
                             "medusa", "--rrd", str(tmp_path / "k.rrd"), "--serve", "--grpc-port", str(ports[0]),
                             "--web-port", str(ports[1]), "-q"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert "serving" in proc.stderr.readline()
        socket.create_connection(("127.0.0.1", ports[0]), timeout=5).close()  # the server is up
    finally:
        proc.kill()
        proc.wait()
        proc.stderr.close()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", ports[0]), timeout=0.5).close()
        except OSError:
            break
        time.sleep(0.2)
    else:
        pytest.fail("the rerun server outlived the killed replay")


def test_serve_on_a_port_in_use_is_one_line_before_the_work(tmp_path):
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    try:
        res = run_cli("replay", SAMPLES / "incident.mcap", "--rrd", tmp_path / "x.rrd", "--serve", "--web-port",
                      s.getsockname()[1])
    finally:
        s.close()
    assert res.returncode == 2 and "--web-port" in res.stderr and "in use" in res.stderr
    assert not (tmp_path / "x.rrd").exists()


def _blueprint_values(rrd, component):
    reader = RrdReader(str(rrd))
    out = []
    for c in reader.stream(store=reader.blueprints()[0]).to_chunks():
        rb = c.to_record_batch()
        if component in rb.schema.names:
            out.append(rb.column(component).to_pylist()[-1][0])
    return out


def test_the_view_opens_on_the_homing_and_its_first_two_minutes(replayed):
    out, rrd, _ = replayed
    (bounds,) = _blueprint_values(rrd, "VisualBounds2D:range")
    x0, x1 = bounds["x_range"]  # East
    y0, y1 = bounds["y_range"]  # -North
    # the target and its radius inside, the transit's start (-60 N, 40 E, 60 s before the fault) outside
    tn, te, r = out["target"]["n"], out["target"]["e"], 10.0
    assert x0 <= te - r and te + r <= x1 and y0 <= -tn - r and -tn + r <= y1
    assert not (x0 <= 40.0 <= x1 and y0 <= 60.0 <= y1)
    spans = _blueprint_values(rrd, "TimeAxis:view_range")
    assert spans and all(s == {"start": -10_000_000_000, "end": 120_000_000_000} for s in spans)


def test_the_explanation_leads_with_the_time_budget(replayed):
    out, _, _ = replayed
    first = out["explanations"][0]
    assert first.startswith("budget: the fault left the vehicle")
    # the current of the scenario is 2 cm/s East; the numbers are the line's own budget
    import re

    net = float(re.search(r"([-\d.]+) cm/s net", first).group(1))
    toward = float(re.search(r"so ([-\d.]+) cm/s toward", first).group(1)) if "so " in first else None
    along = float(re.search(r"adds ([-+\d.]+) cm/s along", first).group(1))
    if toward is not None:
        assert net == pytest.approx(toward + along, abs=0.11)
    assert not any("arrived -" in e for e in out["explanations"])  # a signed number never says "later"


def test_the_distance_panel_frames_the_whole_log_and_leaves_the_legend_room(replayed, incident):
    """Before, the legend covered the distance curves; the panel's range now runs from 0 to
    past the transit's start (hypot(60, 40) m from the target) and the opening two minutes
    keep to its lower 60 %, under the legend."""
    from replay.logs import read_log

    out, rrd, _ = replayed
    df = read_log(incident)
    d = np.hypot(df.x - out["target"]["n"], df.y - out["target"]["e"]).to_numpy()
    t = df.t.to_numpy() - out["fault_s"]
    (dist,) = [r for r in _blueprint_values(rrd, "ScalarAxis:range") if r[0] == 0.0]
    assert dist[1] >= math.hypot(60.0, 40.0)
    assert np.nanmax(d[(t >= -10) & (t <= 120)]) <= 0.6 * dist[1]
