"""`python -m replay.cli.child CMD [options] -- LOG...`: one log of a batch, run by a worker in
a child process of its own (batch.run_task starts it by module name, so nothing below the
command line imports it). The command's own CLI with --json, plus a `_log` object (the log's
provenance from the same ingest) in the printed JSON."""
from __future__ import annotations

import io
import json
import sys
from contextlib import redirect_stdout


PRELOAD = {"calibrate": ("estimators.calibrate", "estimators.phases"),
           "fit": ("estimators.fit",),
           "replay": ("estimators.fit", "replay.pipeline", "replay.render", "rerun")}


def cap_address_space(command: str) -> None:
    """Cap the address space at what the loaded program holds plus AUV_REPLAY_MEMORY_LIMIT
    bytes (0: no cap): the log's run may add that much. Set once the command's libraries are
    loaded: under a cap set before them, OpenBLAS's start-up spun for minutes instead of
    failing, and a cap below what a forked child already holds left a thread's start hung."""
    import importlib
    import os
    import resource

    limit = int(os.environ.get("AUV_REPLAY_MEMORY_LIMIT", "0") or 0)
    if limit <= 0:
        return
    for name in ("numpy", "pandas", "scipy.special", "scipy.optimize", "numba", "replay.logs",
                 *PRELOAD.get(command, ())):
        importlib.import_module(name)
    with open("/proc/self/statm") as f:  # pages of address space the loaded program holds
        loaded = int(f.read().split()[0]) * resource.getpagesize()
    cap = loaded + limit
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))


def main(argv: list[str]) -> None:
    cap_address_space(argv[0] if argv else "")
    sys.exit(run_job(argv))


def run_job(argv: list[str]) -> int:
    """One log's command (`CMD [options] -- LOG...`): its JSON, with the log's provenance, on
    stdout; its exit code returned. A forked child runs several, one after another
    (replay.isolation), so nothing of one is left for the next: the reader's hook is removed
    and both streams are flushed."""
    from .. import logs
    from ..batch import jsonable, log_provenance
    from .app import main as cli_main

    seen: list = []
    logs.on_open.append(seen.append)
    buf = io.StringIO()
    code = 0
    try:
        with redirect_stdout(buf):
            cli_main([argv[0], "--json", "-q", *argv[1:]])  # before the "--" that ends the options
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        logs.on_open.remove(seen.append)
    text = buf.getvalue().strip()
    try:
        out = json.loads(text) if text else {}
    except ValueError:
        out = {}
    if seen:
        out["_log"] = log_provenance(seen[-1])
    print(json.dumps(out, allow_nan=False, default=jsonable))
    sys.stdout.flush()
    sys.stderr.flush()
    return code


if __name__ == "__main__":
    main(sys.argv[1:])
