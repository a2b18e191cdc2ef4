"""The viewer a replay opens: a headless viewer over --connect, `auv-replay view` on a
virtual screen, both put at the fault and paused over the viewer's control connection."""
import pytest

from tests.conftest import free_port, run_cli, software_vulkan, virtual_screen
from tests.test_replay import SAMPLES


@pytest.fixture(scope="module")
def sample_rrd(tmp_path_factory):
    rrd = tmp_path_factory.mktemp("view") / "incident.rrd"
    res = run_cli("replay", SAMPLES / "incident.mcap", "--vehicle", "medusa", "--rrd", rrd, "-q")
    assert res.returncode == 0, res.stderr
    return rrd


def _cursor(client):
    state = client.get_state()
    (rec,) = [r for r in state.recordings if r.store_id == state.active_recording]
    return rec.current_timeline, rec.current_time


@pytest.mark.slow(5)
@pytest.mark.skipif(not software_vulkan(), reason="a headless viewer needs a Vulkan driver (mesa-vulkan-drivers)")
def test_a_connected_viewer_opens_paused_at_the_fault(tmp_path):
    """A real viewer (the bundled one, headless) gets the replay over --connect. Before, it
    followed the data in: its cursor went to the end of the log, 1,140 s after the fault, and a
    screenshot showed whatever the cursor reached. Now it stays at the fault, paused."""
    import time

    import rerun as rr
    import rerun_cli

    exe = str(__import__("pathlib").Path(rerun_cli.__file__).parent / "rerun")
    port = free_port()
    # a small window: software rendering takes a core from the suite's other worker
    client = rr.Viewer.spawn(headless=True, port=port, executable_path=exe,
                             extra_args=["--bind", "127.0.0.1", "--window-size", "640x400"])
    try:
        res = run_cli("replay", SAMPLES / "incident.mcap", "--vehicle", "medusa", "--rrd", tmp_path / "x.rrd",
                      "--connect", f"rerun+http://127.0.0.1:{port}/proxy")
        assert res.returncode == 0, res.stderr
        assert "did not take the time cursor" not in res.stderr
        assert _cursor(client) == ("since_fault", 0)
        time.sleep(1.5)
        assert _cursor(client) == ("since_fault", 0)  # paused: it has not moved
    finally:
        client.quit()


@pytest.mark.slow(6)
@pytest.mark.skipif(not software_vulkan() or not __import__("shutil").which("Xvfb"),
                    reason="needs Xvfb and a Vulkan driver for a native viewer window")
def test_view_opens_a_recording_paused_where_asked(sample_rrd):
    """`auv-replay view` on a virtual screen: the native viewer opens the file with its cursor
    at --at seconds after the fault, paused."""
    import os
    import re
    import subprocess
    import sys
    import time

    import rerun as rr

    with virtual_screen() as display:  # the viewer's window goes with its screen
        env = {**os.environ, "DISPLAY": display, "WGPU_BACKEND": "vulkan"}
        res = subprocess.run([sys.executable, "-m", "replay.cli", "view", str(sample_rrd), "--at", "30"], env=env,
                             capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        url = re.search(r"(rerun\+http://127\.0\.0\.1:\d+/proxy)", res.stderr).group(1)
        client = rr.Viewer.connect(url)
        time.sleep(1.0)
        assert _cursor(client) == ("since_fault", 30_000_000_000)


@pytest.mark.parametrize("name,content,message", [
    ("missing.rrd", None, "no such recording"),
    ("notes.txt", b"hello", "not a Rerun recording (.rrd)"),
    ("cut.rrd", b"RRF2" + bytes(40), "not a whole Rerun recording"),
])
def test_view_refuses_what_is_not_a_whole_recording(tmp_path, name, content, message):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    res = run_cli("view", path)
    assert res.returncode == 2
    assert message in res.stderr and len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
