"""Each log of a batch in a child process of its own, so that a hostile log costs that child,
never the worker: a timeout kills it, an address-space cap bounds it, a crash is a row.

The child is forked from multiprocessing's forkserver, which has imported the project and its
libraries once (numpy, pandas, scipy, numba, the readers, the estimators; `_forkserver_preload`)
and frozen them out of the collector: a child started with `python -m` spent about 1.4 s of
every log importing them. The next log's child is forked while a log runs (`_Spares`), and
each child runs one log only. Where a forkserver cannot be
had (a daemonic process, as the workers of a plain `dask worker` are, may not have children
of multiprocessing's), or AUV_REPLAY_BATCH_SUBPROCESS=1 asks for it, the child is a new
interpreter, `python -m replay.cli.child`, as before."""
from __future__ import annotations

import multiprocessing
import os
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

# every module a child imports, by what `sys.modules` gained in children of calibrate, fit and
# replay of each format (a module missing here is imported again by every child: pymap3d,
# pyarrow.csv and the CSV reader cost a calibrate child 25 ms of its 120). Not rerun: its
# import starts a tokio runtime, whose threads a forked child would not have.
PRELOAD = ["numpy", "pandas", "scipy.optimize", "scipy.special", "numba", "pyarrow.parquet", "pyarrow.csv",
           "pyarrow.pandas_compat", "pymap3d", "pyproj", "psutil", "resource", "sqlite3", "bz2", "zstandard",
           "lz4.frame", "isal.isal_zlib", "mcap.data_stream", "mcap.records", "mcap_ros2.decoder",
           "pymavlink.mavutil", "pymavlink.DFReader", "pymavlink.dialects.v20.ardupilotmega",
           "pymavlink.dialects.v10.ardupilotmega", "pynmea2", "pyulog", "rosbags.rosbag1.reader",
           "rosbags.rosbag2", "rosbags.typesys", "multiprocessing.synchronize",
           "replay.cli.child", "replay.batch", "replay.logs", "replay.logs.csvlog", "replay.logs.mcaplog",
           "replay.logs.rosbag2", "replay.logs.record_walk", "replay.logs.ros1", "replay.logs.mavlink", "replay.logs.ulog", "replay.logs.nmea",
           "replay.model_file", "replay.targets", "estimators.calibrate", "estimators.phases", "estimators.fit",
           "replay.pipeline", "replay.render", "replay.report", "replay.figures", "replay.pdf"]
_context = None


def forkserver_usable() -> bool:
    return (os.environ.get("AUV_REPLAY_BATCH_SUBPROCESS") != "1" and sys.platform.startswith("linux")
            and not multiprocessing.current_process().daemon)


def _forkserver():
    global _context
    if _context is None:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["replay._forkserver_preload"])
        _context = ctx
    return _context


def _start(p) -> None:
    """Start `p`; the forkserver, started with the first, runs OpenBLAS on one thread: the
    pool of threads it starts at import does not survive a fork, and a child under its
    address-space cap then spun for minutes recreating it instead of failing."""
    from multiprocessing import forkserver

    if getattr(forkserver._forkserver, "_forkserver_pid", None) is not None:
        p.start()
        return
    old = os.environ.get("OPENBLAS_NUM_THREADS")
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    try:
        p.start()
    finally:
        if old is None:
            del os.environ["OPENBLAS_NUM_THREADS"]
        else:
            os.environ["OPENBLAS_NUM_THREADS"] = old


def _waiting_child(conn) -> None:
    """A forked child that waits for its log: (argv, memory limit, stdout path, stderr path)
    from `conn`, then runs it; the pipe closed first (its parent gone, or done) ends it."""
    try:
        argv, memory_limit, out_path, err_path = conn.recv()
    except (EOFError, OSError):
        return
    conn.close()
    _child(argv, memory_limit, out_path, err_path)


def _child(argv: list[str], memory_limit: int, out_path: str, err_path: str) -> None:
    """In the forked child: its output to the two files, the environment a batch child runs
    with, then the command (replay.cli.child, which exits with its code)."""
    import importlib
    import warnings

    for fd, path in ((1, out_path), (2, err_path)):
        f = os.open(path, os.O_WRONLY | os.O_TRUNC)
        os.dup2(f, fd)
        os.close(f)
    os.environ.update(RUST_LOG="off", AUV_REPLAY_MEMORY_LIMIT=str(int(memory_limit)))
    warnings.simplefilter("ignore")
    # by module name, as `python -m replay.cli.child ARGV` would, so that nothing below the
    # command line imports it; the forkserver has it loaded (runpy compiled its source again
    # in every child, 5 ms, where no .pyc is written)
    sys.argv = ["replay.cli.child", *argv]
    importlib.import_module("replay.cli.child").main(argv)


class _Spares:
    """One child forked ahead, waiting for its log, so that the fork and the child's start
    (about 20 ms) happen while the previous log runs, not before the next. Each child still
    runs one log only. A lock: a worker's threads may run logs side by side."""

    def __init__(self):
        self.lock = threading.Lock()
        self.ready = None

    def _fork(self):
        reader, writer = multiprocessing.Pipe(duplex=False)
        # daemonic: an idle spare is ended with its parent (a Dask worker's exit), not waited for
        p = _forkserver().Process(target=_waiting_child, args=(reader,), daemon=True)
        _start(p)
        reader.close()
        return p, writer

    def start(self, job):
        """A child running `job`: the spare, or a new child if there is none or it has died."""
        with self.lock:
            got, self.ready = self.ready, None
        p, conn = got or self._fork()
        try:
            conn.send(job)
        except OSError:  # the spare died meanwhile (a kill from outside): a new child instead
            conn.close()
            p.join()
            p.close()
            p, conn = self._fork()
            conn.send(job)
        conn.close()
        return p

    def refill(self) -> None:
        with self.lock:
            if self.ready is not None:
                return
        spare = self._fork()
        with self.lock:
            if self.ready is None:
                self.ready, spare = spare, None
        if spare is not None:  # another thread filled it meanwhile
            spare[1].close()


_spares = _Spares()


def run_child(argv: list[str], timeout: float, memory_limit: int, on_exit=None):
    """(exit code, or None after a timeout; stdout; stderr) of `replay.cli.child ARGV` in a
    child of its own. `on_exit(pid)` is called once the child is gone (its temporary files)."""
    if not forkserver_usable():
        return _run_interpreter(argv, timeout, memory_limit, on_exit)
    with tempfile.TemporaryDirectory(prefix="auv-replay-child.") as d:
        out, err = Path(d) / "out", Path(d) / "err"
        out.touch()
        err.touch()
        p = _spares.start((argv, memory_limit, str(out), str(err)))
        try:
            _spares.refill()  # the next log's child forks while this one runs
            p.join(timeout)
            code = None if p.is_alive() else p.exitcode
        finally:  # a timeout, or Ctrl-C / SIGTERM in this process: the child goes too
            if p.is_alive():
                p.kill()
                p.join()
            if on_exit is not None:
                on_exit(p.pid)
            p.close()
        return code, out.read_text(errors="replace"), err.read_text(errors="replace")


def _run_interpreter(argv, timeout, memory_limit, on_exit):
    # the child caps its own address space once its libraries are loaded (cli/child.py): a
    # cap set before them made OpenBLAS spin in its start-up instead of failing
    env = dict(os.environ, RUST_LOG="off", PYTHONWARNINGS="ignore", AUV_REPLAY_MEMORY_LIMIT=str(int(memory_limit)))
    proc = subprocess.Popen([sys.executable, "-m", "replay.cli.child", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, stdin=subprocess.DEVNULL)
    try:
        out_s, err_s = proc.communicate(timeout=timeout)
        return proc.returncode, out_s, err_s
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        return None, "", ""
    finally:
        if on_exit is not None:
            on_exit(proc.pid)
