"""Atomic file output: write to a temporary file beside the target and rename on success."""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)  # symlinks and hard links included
    except OSError:
        return False


def check_output(output: str | Path, allowed: tuple[str, ...], option: str = "-o",
                 inputs: list | tuple = ()) -> tuple[Path, str]:
    """The output path and its suffix, or a one-line error naming the option, what it
    accepts, the missing folder, or the input it would overwrite."""
    from .errors import BadInputError

    path = Path(output)
    for inp in inputs:
        inp = Path(inp)
        victims = sorted(inp.iterdir()) if inp.is_dir() else [inp]
        for v in victims:
            if path.exists() and _same_file(path, v):
                raise BadInputError(f"{option} {path}: that is the input log {v}; it would be overwritten, so "
                                    "nothing was done: write elsewhere")
    if not str(output).strip():
        raise BadInputError(f"{option}: empty path; give a file name ending in {' or '.join(allowed)}")
    suffix = path.suffix.lower()
    if suffix not in allowed:
        raise BadInputError(f"{option} {path}: unknown output format {suffix or '(none)'}; use {' or '.join(allowed)}")
    if not path.parent.exists():
        raise BadInputError(f"{option} {path}: folder {path.parent} does not exist")
    return path, suffix


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path in the target's folder; rename it onto `path` only on success."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent if str(path.parent) else ".")
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; the output is an ordinary file
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
