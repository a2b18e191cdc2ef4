"""`auv-replay view`: open a recording `replay` wrote in the native viewer, paused at the fault."""
from __future__ import annotations

from pathlib import Path

import click

from ..errors import BadInputError
from .help import Num, command, option
from .options import stack, verbosity

EXAMPLES = (
    ("Open the replay's recording, paused at the fault:", "auv-replay view sample_logs/incident.rrd"),
    ("Paused two minutes into the homing instead:", "auv-replay view incident.rrd --at 120"),
)


def register(group):
    @command(group, examples=EXAMPLES)
    @stack(click.argument("rrd", metavar="RECORDING.rrd", type=click.Path(path_type=Path)),
           option("--at", "at_s", type=Num(-1e7, 1e7, unit="s"), default=0.0, show_default=True, section="Viewer",
                  help="Where the time cursor opens [s since the fault]."),
           verbosity)
    def view(rrd: Path, at_s: float):
        """Open a recording in the native viewer, paused at the fault (the viewer plays from the
        log's first second otherwise). Use --serve of replay for a browser, or `rerun --serve-web`."""
        from ..render import rrd_problem
        from . import viewer

        if not rrd.is_file():
            raise BadInputError(f"{rrd}: no such recording (replay writes one: auv-replay replay LOG)")
        if rrd.suffix.lower() != ".rrd":
            raise BadInputError(f"{rrd}: not a Rerun recording (.rrd); replay writes one with --rrd")
        problem = rrd_problem(rrd)
        if problem:
            raise BadInputError(f"{rrd}: not a whole Rerun recording ({problem}); write it again with replay")
        url = viewer.spawn_viewer("view", f"open it with `{viewer.rerun_command()} {rrd}`")
        viewer.open_at_fault(url, rrd, at_s)
        click.echo(f"auv-replay: {rrd} is open in the viewer at {url}, paused {at_s:+g} s from the fault", err=True)

    return view
