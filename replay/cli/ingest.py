"""`auv-replay ingest`: a log's canonical table, as Parquet or CSV."""
from __future__ import annotations

import click

from ..io_util import check_output
from .common import check_inputs, log
from .help import command, option
from .options import OUTPUT, log_argument, log_options, open_log_from, stack, verbosity

EXAMPLES = (
    ("A ROS 1 bag as the canonical table (SI units, NED):", "auv-replay ingest trial.bag -o trial.parquet"),
    ("A CSV whose heading column is in radians, as CSV:",
     "auv-replay ingest run.csv --column psi=yaw --heading-units rad -o table.csv"),
)


def register(group):
    @command(group, examples=EXAMPLES)
    @stack(log_argument, log_options,
           option("-o", "--output", type=click.Path(dir_okay=False), required=True, metavar="FILE.parquet|FILE.csv",
                  section=OUTPUT, help="The table: Parquet or CSV, by the suffix."),
           verbosity)
    def ingest(log_paths, output, **log_opts):
        """Write a log's canonical table (t x y psi u v r a_p a_s lat lon; SI, NED)."""
        from ..info import write_table
        from ..io_util import atomic_path

        check_inputs(log_paths)
        out, suffix = check_output(output, (".parquet", ".csv"), inputs=log_paths)
        res = open_log_from(log_paths, **log_opts, digests=True)
        df = res.table
        with atomic_path(out) as tmp:
            write_table(df, tmp, suffix)
        if res.recovery.damaged:
            log.warning("damaged log: %s", df.attrs.get("recovery"))
        click.echo(f"wrote {out}: {len(df)} rows over {df.t.iloc[-1]:.1f} s, columns {' '.join(df.columns)}")

    return ingest
