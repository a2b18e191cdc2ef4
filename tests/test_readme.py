"""The README's commands, as a newcomer copies them: every complete one (no placeholder such
as LOG, HOST or ...) runs from a copy of the checkout's sample logs and exits 0, and the
outputs the README quotes are the ones printed. The first command's block is checked line
for line by tests/test_trust.py."""
from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
PLACEHOLDER = re.compile(r"\bLOG\b|LOG_OR_FOLDER|HOST|\.\.\.|[\[\]{}|]|\(or |model\.json|/data/|OUT\.")


def readme_commands() -> list[str]:
    inline = re.findall(r"`(auv-replay [^`]+)`", README)
    fenced = [ln.split("&& .venv/bin/")[-1] for block in re.findall(r"```sh\n(.*?)```", README, re.S)
              for ln in block.splitlines() if "auv-replay " in ln and not ln.lstrip().startswith("#")]
    cmds = [c.strip() for c in inline + fenced]
    # a command's bare name (a heading, "auv-replay simulate") names it; it is not run
    return sorted({c for c in cmds if not PLACEHOLDER.search(c) and len(c.split()) > 2})


COMMANDS = readme_commands()
# the main job, `auv-replay replay sample_logs/incident.mcap`, is run as written three times by
# test_trust (cold cache, warm, one thread) and its output compared with the README's block;
# a fourth run here would show only what those do
MAIN = "auv-replay replay sample_logs/incident.mcap"


def test_the_readme_has_runnable_commands():
    assert {"auv-replay calibrate sample_logs/trial.csv", MAIN} <= set(COMMANDS)
    assert any(c.startswith("auv-replay simulate --law homing") for c in COMMANDS)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("readme")
    shutil.copytree(ROOT / "sample_logs", d / "sample_logs", ignore=shutil.ignore_patterns("*.rrd", "*.html"))
    return d


@pytest.mark.slow
@pytest.mark.parametrize("command", [c for c in COMMANDS if c != MAIN])
def test_a_readme_command_runs_as_written(command, workdir):
    import contextlib
    import os

    from tests.conftest import virtual_screen

    argv = shlex.split(command)
    with contextlib.ExitStack() as stack:
        env, display = None, None
        if argv[1] == "view":  # it opens the recording the README's replay writes, in a window
            rrd = workdir / argv[2]
            if not rrd.exists():
                made = subprocess.run([sys.executable, "-m", "replay.cli", "replay", "sample_logs/incident.mcap", "-q",
                                       "--vehicle", "medusa"],  # the recording is what matters here, not the fit
                                      cwd=workdir, capture_output=True, text=True, timeout=600)
                assert made.returncode == 0, made.stderr
            display = stack.enter_context(virtual_screen())
            env = {**os.environ, "DISPLAY": display, "WGPU_BACKEND": "vulkan"} if display else \
                {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
        res = subprocess.run([sys.executable, "-m", "replay.cli", *argv[1:]], cwd=workdir, capture_output=True,
                             text=True, timeout=600, env=env)
    assert "Traceback" not in res.stderr
    if argv[1] == "view" and display is None:  # no screen here: refused in one line, as the README says
        assert res.returncode == 2 and "no display" in res.stderr, res.stderr
        return
    assert res.returncode == 0, res.stderr
    if argv[1:3] == ["replay", "sample_logs/medusa_bag"]:
        the_medusa_bag_is_what_its_script_made(res.stdout)


def the_medusa_bag_is_what_its_script_made(text: str):
    """sample_logs/make_samples.py writes the split bags of a homing under law (22) with
    MEDUSA's Δψ of about -90°, which reaches the target's radius."""
    dpsi = float(re.search(r"^onboard controller: .*Δψ̂ = (-?[\d.]+)°", text, re.M).group(1))
    assert dpsi == pytest.approx(-90.0, abs=2.5)
    assert re.search(r"^time to 10 m +\d+ s", text, re.M), text  # logged: it got there


def test_example_4_prints_the_last_switch_the_readme_quotes(workdir):
    m = re.search(r"Example: `(auv-replay simulate --law homing[^`]+)`\s*\(the paper's Example 4: it prints "
                  r"`(last switch at [\d.]+ s)` with the default 10 Hz controller,\s*and `(last switch at [\d.]+ s)` "
                  r"with `--controller-rate continuous`", README)
    assert m, "the README quotes Example 4's last switch for both controllers"
    argv = shlex.split(m.group(1))[1:]
    for extra, quoted in (([], m.group(2)), (["--controller-rate", "continuous"], m.group(3))):
        res = subprocess.run([sys.executable, "-m", "replay.cli", *argv, *extra], cwd=workdir, capture_output=True,
                             text=True, timeout=300)
        assert res.returncode == 0 and quoted in res.stdout, (quoted, res.stdout, res.stderr)


def test_the_readme_states_the_test_time_and_cites_the_paper():
    assert re.search(r"about \d+ minutes on a 2-core machine", README)
    assert "Fault-Tolerant Control for AUVs Using a Single Thruster" in " ".join(README.split())
    assert "../shared" not in README  # a clone has no shared folder
