"""The Rerun viewer beside a replay: a native viewer started for --spawn, a running one for
--connect, the bundled web server for --serve. Each is checked before any work, so a machine
without a display, a closed port or a missing program costs one line, not a whole analysis."""
from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import click

from ..errors import BadInputError

SPAWN_WAIT_S = 20.0
SPAWN_SETTLE_S = 1.5  # a viewer that cannot open a window exits just after it starts listening
SPAWNED: list = []  # the viewers --spawn started (they outlive the replay)


def rerun_exe() -> str | None:
    import shutil

    ours = Path(sys.executable).parent / "rerun"
    return str(ours) if ours.exists() else shutil.which("rerun")


def rerun_binary() -> str | None:
    """The viewer's own program, not the `rerun` script that starts it as a child (a signal
    to the script leaves the program running): what rerun_cli's script itself would run."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    try:
        import rerun_cli
    except ImportError:
        return rerun_exe()
    binary = Path(rerun_cli.__file__).parent / "rerun"
    return str(binary) if binary.is_file() else rerun_exe()


def rerun_command(program: str = "rerun") -> str:
    """How to start `program` (one installed beside this Python: the viewer, or auv-replay
    itself) from this shell: its bare name where the PATH finds ours, else its path (relative
    when it is below the current folder, as the README's .venv is)."""
    import shutil

    ours = Path(sys.executable).parent / program
    found = shutil.which(program)
    if (found and Path(found).resolve() == ours.resolve()) or not ours.exists():
        return program
    try:
        rel = os.path.relpath(ours, Path.cwd())
    except ValueError:
        rel = str(ours)
    return rel if not rel.startswith("..") else str(ours)


def check_ports(bind: str, ports) -> None:
    """--serve's address and ports are free, before any work."""
    if len(set(ports)) < len(ports):
        raise BadInputError(f"--grpc-port and --web-port: both are {ports[0]}; give two different ports")
    for port, opt in zip(ports, ("--grpc-port", "--web-port")):
        fam = socket.AF_INET6 if ":" in bind else socket.AF_INET
        try:
            with socket.socket(fam, socket.SOCK_STREAM) as s:
                s.bind((bind, port))
        except OSError as exc:
            if exc.errno == 98:  # EADDRINUSE
                raise BadInputError(f"{opt} {port}: the port is in use on {bind}; pick another with {opt}") from None
            raise BadInputError(f"--bind {bind}: cannot listen there ({exc.strerror or exc}); use an address of "
                                "this machine, e.g. 127.0.0.1 or 0.0.0.0") from None


def check_url(url: str) -> None:
    """--connect names a viewer that is listening (the SDK only logs a refused connection, 12 s
    later, and exits 0)."""
    from urllib.parse import urlparse

    u = urlparse(url)
    try:
        port = u.port
    except ValueError:
        port = None
    if u.scheme not in ("rerun+http", "rerun+https", "rerun", "http", "https") or not u.hostname or port is None:
        raise BadInputError(f"--connect {url!r}: expected a viewer's URL like rerun+http://127.0.0.1:9876/proxy")
    try:
        socket.create_connection((u.hostname, port), timeout=3.0).close()
    except OSError as exc:
        raise BadInputError(f"--connect {url}: no viewer is listening at {u.hostname}:{port} ({exc.strerror or exc}); "
                            "start one with `rerun`, or use --spawn") from None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _last_line(errlog, proc) -> str:
    import re

    errlog.seek(0)
    text = re.sub(r"\x1b\[[0-9;]*m", "", errlog.read()[-4096:].decode(errors="replace"))
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1].strip() if lines else f"exit {proc.returncode}"


def spawn_viewer(who: str = "--spawn", elsewhere: str = "write the recording and open it elsewhere") -> str:
    """Start a native viewer listening on 127.0.0.1 only, and return its URL once it is up and
    has stayed up (it opened its window); else one line, before any work. The SDK's own spawn
    starts it on every interface and reports a failure only after the analysis."""
    exe = rerun_exe()
    if not exe:
        raise BadInputError(f"{who}: the `rerun` viewer is not installed beside auv-replay (pip install rerun-sdk)")
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise BadInputError(f"{who}: no display to open a viewer on (DISPLAY and WAYLAND_DISPLAY are unset); "
                            f"{elsewhere} where there is one, or use --serve for a browser")
    port = _free_port()
    with tempfile.TemporaryFile() as errlog:  # the viewer keeps its own copy of the descriptor
        proc = subprocess.Popen([exe, "--bind", "127.0.0.1", "--port", str(port)], stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=errlog, start_new_session=True)
        deadline, up_since = time.monotonic() + SPAWN_WAIT_S, None
        while True:
            if proc.poll() is not None:
                raise BadInputError(f"{who}: the viewer could not start ({_last_line(errlog, proc)}); "
                                    f"{elsewhere}, or use --serve")
            if up_since is None:
                with contextlib.suppress(OSError):
                    socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                    up_since = time.monotonic()
            elif time.monotonic() - up_since > SPAWN_SETTLE_S:
                SPAWNED.append(proc)  # it outlives this process: the person closes it
                return f"rerun+http://127.0.0.1:{port}/proxy"
            if time.monotonic() > deadline:
                _stop(proc)
                raise BadInputError(f"{who}: the viewer did not listen on 127.0.0.1:{port} within "
                                    f"{SPAWN_WAIT_S:.0f} s")
            time.sleep(0.1)


def open_at_fault(url: str, rrd: Path | None = None, at_s: float = 0.0) -> None:
    """Drive the viewer at `url` (a --spawn'ed or --connect'ed one): open the recording file
    `rrd` if given, then put its time cursor `at_s` seconds after the fault, paused. A blueprint
    cannot say where the cursor opens (Rerun 0.47's TimePanel has no cursor and no play state),
    so the viewer is told over its control connection (`rerun.Viewer`), as Rerun's docs advise;
    without it the viewer plays from the first second of the log, and what a screenshot for a
    ticket shows depends on when it is taken."""
    import rerun as rr

    from ..render import SINCE

    try:
        client = rr.Viewer.connect(url)
        if rrd is not None:
            client.open(str(Path(rrd).resolve()))
        client.set_time(SINCE, duration=float(at_s), play_state="paused")
    except (ConnectionError, RuntimeError, TimeoutError, OSError) as exc:
        from .common import log

        # the recording is written and shown; only the cursor could not be placed
        log.warning("the viewer at %s did not take the time cursor (%s); it opens where it chooses", url, exc)


def _stop(proc) -> None:
    import signal

    # the `rerun` script runs the viewer binary as a child: stop the whole group
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def _wait_listening(proc, errlog, host, bind, ports) -> None:
    deadline, up = time.monotonic() + 30.0, set()
    while len(up) < len(ports):
        if proc.poll() is not None:
            raise BadInputError(f"--serve: the rerun server stopped ({_last_line(errlog, proc)})")
        if time.monotonic() > deadline:
            raise BadInputError(f"--serve: the rerun server did not listen on {bind} ports "
                                f"{', '.join(map(str, ports))} within 30 s")
        for port in ports:
            with contextlib.suppress(OSError):
                socket.create_connection((host, port), timeout=0.2).close()
                up.add(port)
        time.sleep(0.1)


# The page rerun's web server sends asks Google for a web font (its loading screen's); a
# viewer served from a lab machine should make no request beyond it.
_FONT_LINKS = re.compile(rb"<link\b[^>]*?//fonts\.(?:googleapis|gstatic)\.com[^>]*>", re.I)
_HOP_HEADERS = {"connection", "transfer-encoding", "content-length", "keep-alive"}


def _web_front(bind: str, web_port: int, inner_port: int):
    """The web viewer served on (bind, web_port): each request passed to rerun's own web
    server on a loopback port, and its HTML with the font links taken out (the viewer draws
    with the fonts in its own code). The standard library's threading HTTP server, in a
    daemon thread; returns it, to be shut down."""
    import http.server
    import threading
    import urllib.error
    import urllib.request

    class Front(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 (http.server's name)
            req = urllib.request.Request(f"http://127.0.0.1:{inner_port}{self.path}",
                                         headers={"Accept-Encoding": "identity"})
            try:
                with urllib.request.urlopen(req, timeout=60) as r:
                    status, headers, body = r.status, r.headers, r.read()
            except urllib.error.HTTPError as e:
                status, headers, body = e.code, e.headers, e.read()
            except OSError:
                self.send_error(502, "the rerun web server does not answer")
                return
            if (headers.get("Content-Type") or "").startswith("text/html"):
                body = _FONT_LINKS.sub(b"", body)
            self.send_response(status)
            for k, v in headers.items():
                if k.lower() not in _HOP_HEADERS:
                    self.send_header(k, v)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):  # the terminal stays for our own lines
            pass

    class Server(http.server.ThreadingHTTPServer):
        address_family = socket.AF_INET6 if ":" in bind else socket.AF_INET
        daemon_threads = True

    srv = Server((bind, web_port), Front)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv


def _die_with_parent() -> None:
    """Run in the server's process before it starts: it gets a SIGTERM when this process dies,
    however it dies (killed with SIGKILL, nothing here can stop it; a server left behind so
    served on, at 75 % of a core)."""
    import ctypes

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG (Linux)


def serve(rrd_path: Path, bind: str, grpc_port: int, web_port: int) -> None:
    """Serve the finished recording with the bundled `rerun --serve-web` (its gRPC server and
    web viewer) on `bind`, until Ctrl-C; the web viewer's pages through `_web_front`. The
    SDK's own serve_grpc listens on every interface and has no address option, so it is not
    used."""
    from urllib.parse import quote

    exe = rerun_binary()
    if not exe:
        raise BadInputError("--serve: the `rerun` program is not installed beside auv-replay (pip install rerun-sdk)")
    inner = _free_port()
    cmd = [exe, "--serve-web", "--bind", bind, "--port", str(grpc_port), "--web-viewer-port", str(inner),
           str(rrd_path)]
    errlog = tempfile.TemporaryFile()  # a file, not a pipe: a server that talks for hours never blocks on it
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=errlog,
                            start_new_session=True, preexec_fn=_die_with_parent)
    host = "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind
    front = None
    try:
        _wait_listening(proc, errlog, host, bind, (grpc_port, inner))
        try:
            front = _web_front(bind, web_port, inner)
        except OSError as exc:
            raise BadInputError(f"--web-port {web_port}: cannot listen on {bind} ({exc.strerror or exc})") from None
        shown = f"[{host}]" if ":" in host else host
        grpc_url = f"rerun+http://{shown}:{grpc_port}/proxy"
        click.echo(f"auv-replay: serving {rrd_path} on {bind}: open http://{shown}:{web_port}/?url="
                   f"{quote(grpc_url, safe='')} (Ctrl-C to stop)", err=True)
        try:
            while proc.poll() is None:
                time.sleep(0.5)
        except KeyboardInterrupt:
            return
        raise BadInputError(f"--serve: the rerun server stopped ({_last_line(errlog, proc)})")
    finally:
        if front is not None:
            front.shutdown()
            front.server_close()
        _stop(proc)
        errlog.close()
