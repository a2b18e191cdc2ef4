"""The `auv-replay` group: it registers one module per command and maps every error to one
line on stderr and its exit code (DESIGN.md section 6)."""
from __future__ import annotations

import contextlib
import json
import sys

import click

from .. import __version__
from ..errors import AuvReplayError
from ..io_util import printable
from . import batch, calibrate, fit, info, ingest, levels, replay_cmd, simulate, sweep, view
from .common import _state, set_verbosity


class Group(click.Group):
    """The commands in the order of the work: look, simulate, calibrate, fit, replay, plan, scale."""

    def list_commands(self, ctx):
        return list(self.commands)


@click.group(cls=Group, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100},
             epilog="Each command's --help has its options by section, examples and the exit codes. Exit codes: 0 "
                    "done, 1 internal error, 2 bad input, 3 too little data for an answer.")
@click.version_option(__version__, "--version", prog_name="auv-replay")
@click.option("-v", "--verbose", count=True, help="More detail on stderr; -v also shows tracebacks of internal errors.")
@click.option("-q", "--quiet", is_flag=True, help="Only errors on stderr.")
@click.pass_context
def cli(ctx: click.Context, verbose: int, quiet: bool) -> None:
    """Calibrate, fit and replay single-thruster emergency homing of MEDUSA-class vehicles."""
    set_verbosity(ctx, verbose, quiet)


for module in (info, ingest, simulate, calibrate, fit, replay_cmd, view, levels, sweep, batch):
    module.register(cli)


class Terminated(BaseException):
    """SIGTERM, raised where the process is, so that it unwinds as Ctrl-C does."""


def _on_term(signum, frame):  # unwinds like Ctrl-C: temporary outputs are removed on the way out
    raise Terminated()


def _fail(message: str, code: int, as_json: bool) -> None:
    """One line on stderr; with --json the refusal is a JSON object on stdout too."""
    click.echo(printable(f"auv-replay: {message}"), err=True)
    if as_json and not _state["json_emitted"]:
        text = message.removeprefix("error: ")
        click.echo(json.dumps({"error": text, "exit_code": code}, ensure_ascii=False))
    sys.exit(code)


def main(argv: list[str] | None = None) -> None:
    """Console entry point: run the click group and map errors to exit codes."""
    args = list(sys.argv[1:] if argv is None else argv)
    verbose = any(a in ("-v", "--verbose") or (a.startswith("-v") and set(a[1:]) == {"v"}) for a in args)
    as_json = "--json" in args
    _state["json_emitted"] = False
    import signal

    with contextlib.suppress(ValueError):  # not the main thread (an embedding caller): leave it
        signal.signal(signal.SIGTERM, _on_term)
    try:
        cli.main(args=argv, prog_name="auv-replay", standalone_mode=False)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.ClickException as exc:
        # one line, as for every other bad input; the usage is what --help is for
        msg = exc.format_message()
        ctx = getattr(exc, "ctx", None)
        if isinstance(exc, click.UsageError) and ctx is not None:
            msg += f" (see '{ctx.command_path} --help')"
        _fail(f"error: {msg}", exc.exit_code, as_json)
    except (click.exceptions.Abort, KeyboardInterrupt):
        click.echo("auv-replay: interrupted", err=True)
        sys.exit(130)
    except AuvReplayError as exc:
        _fail(f"error: {exc}", exc.exit_code, as_json)
    except Terminated:
        click.echo("auv-replay: terminated", err=True)
        sys.exit(143)
    except BrokenPipeError:
        sys.exit(1)
    except Exception as exc:  # an internal error: one line, traceback with -v
        if verbose:
            raise
        _fail(f"internal error: {type(exc).__name__}: {exc} (run with -v for the traceback)", 1, as_json)
