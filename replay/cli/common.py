"""What every command module shares: number and pair parsing, the controller rate, the
verbosity options, strict JSON on stdout, and the mapping of estimator errors to exit codes."""
from __future__ import annotations

import json
import logging
import math
import sys
import time
from pathlib import Path

import click

from ..errors import BadInputError

log = logging.getLogger("auv_replay")

MAX_CONTROLLER_HZ = 1000.0


def floats(text: str, n: int, option: str, what: str) -> tuple[float, ...]:
    """`n` finite comma-separated numbers, or a one-line error naming the option."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise BadInputError(f"{option}: expected {what}, got {text!r}")
    return values


def controller_rate(text: str) -> float | None:
    """--controller-rate: a rate in Hz, or None for 'continuous'."""
    if str(text).lower() in ("continuous", "cont", "none"):
        return None
    try:
        rate = float(text)
    except ValueError:
        rate = float("nan")
    if not (0 < rate <= MAX_CONTROLLER_HZ):
        raise BadInputError(f"--controller-rate: expected a rate in Hz (above 0, at most {MAX_CONTROLLER_HZ:g}) or "
                            f"'continuous', got {text!r}")
    return rate


def rate_text(rate: float | None) -> str:
    return "continuous" if rate is None else f"{rate:g} Hz"


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A Python warning (numpy's RuntimeWarnings included) as one of the tool's own warning
    lines, where it came from in brackets, not a raw two-line report."""
    log.warning("%s: %s (%s:%d)", category.__name__, message, Path(filename).name, lineno)


def set_verbosity(ctx: click.Context, verbose: int, quiet: bool) -> None:
    level = logging.ERROR if quiet else (logging.DEBUG if verbose > 1 else logging.INFO if verbose else logging.WARNING)
    logging.basicConfig(level=level, format="auv-replay: %(levelname)s: %(message)s", stream=sys.stderr, force=True)
    from ..io_util import PrintableFormatter

    for h in logging.getLogger().handlers:  # names from the log are data, never terminal commands
        h.setFormatter(PrintableFormatter(h.formatter or logging.Formatter()))
    import warnings

    warnings.showwarning = _show_warning
    root = ctx.find_root()
    if root.obj is None:
        root.obj = {}
    root.obj.update({"verbose": verbose, "quiet": quiet})


def is_quiet() -> bool:
    ctx = click.get_current_context(silent=True)
    return bool(ctx and (ctx.find_root().obj or {}).get("quiet", False))


def is_verbose() -> bool:
    ctx = click.get_current_context(silent=True)
    return bool(ctx and (ctx.find_root().obj or {}).get("verbose", 0))


def progress_printer(prefix: str = ""):
    """A `progress(msg)` for stderr, with the seconds since now; silent under -q."""
    quiet, t0 = is_quiet(), time.perf_counter()

    def progress(msg: str) -> None:
        if not quiet:
            click.echo(f"auv-replay: [{time.perf_counter() - t0:5.1f} s] {prefix}{msg}", err=True)

    return progress


def every_2s(say):
    """`done(k, n)` that passes on to `say(k, n, seconds)` at most every 2 s, and always the
    last (k == n): a progress line for a long loop without a line per step."""
    t0 = time.perf_counter()
    last = [t0]

    def done(k: int, n: int) -> None:
        now = time.perf_counter()
        if k < n and now - last[0] < 2.0:
            return
        last[0] = now
        say(k, n, now - t0)

    return done


def counting(prefix: str, noun: str):
    """`done(k, n)`: "PREFIX k of n NOUN, R/s, about S s left" on stderr, at most every 2 s."""
    progress = progress_printer(prefix)

    def say(k, n, el):
        rate = k / el if el > 0 else 0.0
        left = f", about {(n - k) / rate:.0f} s left" if 0 < k < n and rate > 0 else ""
        progress(f"{k:,} of {n:,} {noun}, {rate:,.0f}/s{left}")

    return every_2s(say)


_state = {"json_emitted": False}  # a command printed its JSON object: a refusal after it adds none


def emit_json(obj) -> None:
    """The one JSON object of a --json command, on stdout."""
    click.echo(dumps(obj))
    _state["json_emitted"] = True


def dumps(obj, indent: int | None = 2) -> str:
    """Strict JSON: NaN and infinities become null (json's default writes NaN and Infinity,
    which no JSON parser but Python's reads)."""

    def clean(o):
        if isinstance(o, float):
            return o if math.isfinite(o) else None
        if isinstance(o, dict):
            return {str(k): clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if hasattr(o, "item") and callable(o.item):  # numpy scalars
            return clean(o.item())
        return o

    return json.dumps(clean(obj), indent=indent, allow_nan=False)


def check_inputs(log_paths, members: bool = True) -> None:
    """The inputs exist and are files or folders before anything else is looked at (an
    output path included)."""
    from ..logs import check_paths

    check_paths([Path(p) for p in log_paths], members=members)


def estimate(fn, *args, **kwargs):
    """Run an estimator, turning its errors into ours (exit codes 2 and 3)."""
    from estimators.errors import EstimationError, TooLittleData

    from ..errors import InsufficientDataError

    try:
        return fn(*args, **kwargs)
    except EstimationError as exc:
        raise BadInputError(str(exc)) from None
    except TooLittleData as exc:
        from estimators.calibrate import NotASpiral

        err = InsufficientDataError(str(exc))
        err.partial = exc.partial
        err.homing = isinstance(exc, NotASpiral)
        raise err from None
    except ArithmeticError as exc:
        raise InsufficientDataError(f"the estimate failed: {exc}") from None


def check_scheduler(scheduler: str | None) -> None:
    import re

    if scheduler and scheduler != "synchronous" and not re.match(r"^(tcp|tls|ws|wss|inproc)://[^\s]+$", scheduler):
        raise BadInputError(f"--scheduler {scheduler!r}: expected a Dask scheduler address like tcp://10.0.0.5:8786, "
                            "or 'synchronous'")


def one_of(*given: tuple[str, object]) -> None:
    """At most one of these (option, value) pairs is given."""
    named = [k for k, v in given if v]
    if len(named) > 1:
        raise BadInputError(f"{' and '.join(named)}: give one of them")


def command_line() -> str:
    """The command as typed, for a report's provenance."""
    import shlex

    return shlex.join(["auv-replay", *sys.argv[1:]])
