"""`--serve`: rerun's own web viewer and gRPC server, on this machine only unless told otherwise.

The server is rerun's CLI (`rerun --serve-web --bind IP`), started once per process and
shared: a second process of the same bench (plant and controller both given --serve) finds
it listening and streams into it. The process that started it keeps it up after its run
until Ctrl-C (as rerun's own script helpers do), then ends it. It runs with CI=true, which
rerun honours: no usage data from the bench's own rerun processes.
"""

from __future__ import annotations

import atexit
import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
from importlib.util import find_spec
from pathlib import Path

from mr_hil.node.life import interrupt_on_sigterm

START_S = 20.0  # the CLI starts in well under a second; a loaded machine gets time

_server: subprocess.Popen | None = None
_url: str | None = None


def rerun_cli() -> str:
    """The rerun binary of the installed rerun-sdk (run directly, so that ending it ends it)."""
    spec = find_spec("rerun_cli")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("rerun's command-line viewer is not installed (pip install rerun-sdk)")
    return str(Path(next(iter(spec.submodule_search_locations))) / ("rerun.exe" if os.name == "nt" else "rerun"))


def _end_with_parent() -> None:
    """Linux: the server gets SIGTERM if this process dies without ending it."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _listening(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


def ensure_server(bind: str, grpc_port: int, web_port: int) -> str:
    """Start rerun's web viewer and gRPC server on bind (once); the gRPC URL to stream to."""
    global _server, _url
    if _url is not None:
        return _url
    local = "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind
    url = f"rerun+http://{local}:{grpc_port}/proxy"
    if not _listening(local, grpc_port):
        _server = subprocess.Popen([rerun_cli(), "--serve-web", "--bind", bind, "--port", str(grpc_port),
                                    "--web-viewer-port", str(web_port)], env=dict(os.environ, CI="true"),
                                   stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                   start_new_session=True,  # Ctrl-C is ours to pass on, after the run
                                   preexec_fn=_end_with_parent)
        end = time.monotonic() + START_S
        while not (_listening(local, grpc_port) and _listening(local, web_port)):
            if _server.poll() is not None:
                if _listening(local, grpc_port):  # another process of the bench got there first
                    _server = None
                    break
                raise RuntimeError(f"rerun --serve-web exited with {_server.returncode}; are ports {grpc_port} "
                                   f"and {web_port} on {bind} free?")
            if time.monotonic() > end:
                _server.kill()
                raise RuntimeError(f"rerun --serve-web did not listen on {bind}:{grpc_port} within {START_S:g} s")
            time.sleep(0.05)
        if _server is not None:
            atexit.register(_serve_until_interrupted, web_port)
            web = f"http://{local}:{web_port}/?url={urllib.parse.quote(url, safe='')}"
            print(f"rerun: web viewer at {web} (from another machine: ssh -L {web_port}:127.0.0.1:{web_port} "
                  f"-L {grpc_port}:127.0.0.1:{grpc_port} THIS_HOST, then open the same address)",
                  file=sys.stderr, flush=True)
    _url = url
    return url


def _serve_until_interrupted(web_port: int) -> None:
    if _server is None or _server.poll() is not None:
        return
    print(f"rerun: still serving the web viewer on port {web_port}; Ctrl-C to stop", file=sys.stderr, flush=True)
    previous = interrupt_on_sigterm()
    try:
        while _server.poll() is None:
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        _server.terminate()  # (nothing to do if it has ended)
        try:
            _server.wait(1.0)
        except subprocess.TimeoutExpired:
            _server.kill()
            _server.wait()
