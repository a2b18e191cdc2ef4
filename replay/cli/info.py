"""`auv-replay info`: what a log holds (streams, rates, span, gaps, roles, recovery)."""
from __future__ import annotations

from pathlib import Path

import click

from ..io_util import printable
from .common import check_inputs, emit_json
from .help import command
from .options import json_option, log_argument, log_options, open_log_from, stack, verbosity

EXAMPLES = (
    ("What a trial log holds, and which topics fill which role:", "auv-replay info trial.mcap"),
    ("The same as JSON, for a script:", "auv-replay info flight.BIN --json"),
)


def register(group):
    @command(group, examples=EXAMPLES)
    @stack(log_argument, log_options, json_option, verbosity)
    def info(log_paths, as_json, **log_opts):
        """Streams, rates, time span, gaps, detected roles and recovery status of a log."""
        from ..info import render, summarise

        check_inputs(log_paths)
        res = open_log_from(log_paths, **log_opts, digests=True)
        data = summarise(res, [Path(p) for p in log_paths], log_opts["max_gap"])
        if as_json:
            emit_json(data)
        else:
            click.echo(printable(render(data), keep_newlines=True))

    return info
