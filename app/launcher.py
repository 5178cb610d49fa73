"""Start and stop a real dashboard server on loopback, for the tests and the scripts.

``python -m mpclab.app.server`` (what ``mpclab serve`` runs) in a subprocess on free
ports; ready once ``GET /api/health`` answers 200 and the Viser port accepts a connection;
stopped with SIGTERM, then killed after a timeout::

    with ServerProcess(env={"MPCLAB_MAX_SESSIONS": "8"}) as server:
        httpx.get(server.base + "/api/state")

The standard library only: importable from a script without the web stack.
"""

from __future__ import annotations

import contextlib
import ipaddress
import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Mapping, Sequence
from pathlib import Path
from urllib.parse import urlsplit

HOST = "127.0.0.1"
READY_TIMEOUT_S = 300.0  # a fresh cache compiles the controllers' C first
STOP_TIMEOUT_S = 15.0  # SIGTERM, then SIGKILL after this long
POLL_S = 0.25

# loopback only: never through a proxy from the environment
_OPENER = urllib.request.build_opener(urllib.request.ProxyHandler({}))


def free_port(host: str = HOST) -> int:
    """A TCP port free on host now (the OS's pick; another process may take it later)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class ServerProcess:
    """A real server subprocess: ``start()`` (or ``with``) starts it and waits until it
    answers; ``stop()`` ends it. ``port``/``viser_port`` None: free ones. ``env``: variables
    added to this process's environment. ``log_path`` None: a temporary log, removed at
    ``stop()``; the log's tail goes into the error when the server does not start."""

    def __init__(
        self,
        *,
        host: str = HOST,
        port: int | None = None,
        viser_port: int | None = None,
        env: Mapping[str, str] | None = None,
        args: Sequence[str] = (),
        log_path: Path | str | None = None,
        cwd: Path | str | None = None,
        ready_timeout_s: float = READY_TIMEOUT_S,
    ):
        self.host = host
        self.port = port or free_port(host)
        self.viser_port = viser_port or free_port(host)
        self.base = f"http://{host}:{self.port}"
        self.env = {k: str(v) for k, v in (env or {}).items()}
        self.args = list(args)
        self.cwd = cwd
        self.ready_timeout_s = ready_timeout_s
        self._own_log = log_path is None
        self.log_path = Path(log_path) if log_path is not None else None
        self.proc: subprocess.Popen | None = None
        self._log = None

    # ------------------------------------------------------------------ info
    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    @property
    def command(self) -> list[str]:
        return [
            sys.executable,
            "-m",
            "mpclab.app.server",
            "--host",
            self.host,
            "--port",
            str(self.port),
            "--viser-port",
            str(self.viser_port),
            *self.args,
        ]

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_text(self) -> str:
        if self.log_path is None or not self.log_path.exists():
            return ""
        return self.log_path.read_text(errors="replace")

    # ------------------------------------------------------------------ life
    def start(self) -> ServerProcess:
        """Start the subprocess and wait until it answers; raises RuntimeError (with the
        log's tail) when it exits or does not answer within ready_timeout_s."""
        if self.proc is not None:
            raise RuntimeError("already started")
        if self.log_path is None:
            fd, name = tempfile.mkstemp(prefix="mpclab-server-", suffix=".log")
            os.close(fd)
            self.log_path = Path(name)
        self._log = open(self.log_path, "w")  # closed in stop()
        self.proc = subprocess.Popen(
            self.command,
            cwd=self.cwd,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **self.env},
        )
        try:
            self.wait_ready(self.ready_timeout_s)
        except Exception as exc:
            tail = self.log_text()[-4000:]
            self.stop()
            raise RuntimeError(f"server at {self.base} did not start ({exc}):\n{tail}") from exc
        except BaseException:  # KeyboardInterrupt: never leave the server behind
            self.stop()
            raise
        return self

    def _answers(self) -> bool:
        try:
            with _OPENER.open(self.base + "/api/health", timeout=5.0) as r:
                if r.status != 200:
                    return False
        except (OSError, urllib.error.URLError):
            return False
        # an HTTP request, not a bare connection: viser logs a connection closed before
        # its request line as a failed WebSocket handshake, with three tracebacks
        try:
            with _OPENER.open(f"http://{self.host}:{self.viser_port}/mpclab-ready", timeout=5.0):
                return True
        except urllib.error.HTTPError:  # any answer (404 here) means the port serves
            return True
        except (OSError, urllib.error.URLError):
            return False

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Poll until the API and the Viser port answer; RuntimeError if the process exits
        first, TimeoutError after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while not self._answers():
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"server did not answer within {timeout_s} s")
            time.sleep(POLL_S)

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        """SIGTERM, then SIGKILL after timeout_s; returns the exit code (None: never
        started). Idempotent."""
        code = None
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.terminate()
                try:
                    self.proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(timeout_s)
            code = self.proc.returncode
        if self._log is not None:
            self._log.close()
            self._log = None
        if self._own_log and self.log_path is not None:
            with contextlib.suppress(OSError):
                self.log_path.unlink()
        return code

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def exit_on_sigterm() -> None:
    """A SIGTERM to this script (``kill``, a CI's timeout) raises SystemExit(143) in its
    main thread, so its ``finally`` blocks stop the server it started and write what they
    write: Python's default handler ends the process at once and leaves the server
    running. Call it from a script's main thread."""
    import signal

    def handler(signum, frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, handler)


def loopback_url(url: str) -> str:
    """``http://HOST:PORT`` of a running server the scripts attach to (``--url``), which
    must be on loopback: their load goes to this machine only. SystemExit otherwise."""
    parts = urlsplit(url)
    host = parts.hostname or ""
    ok = host == "localhost"
    with contextlib.suppress(ValueError):
        ok = ok or ipaddress.ip_address(host).is_loopback
    if parts.scheme != "http" or not ok or parts.port is None:
        raise SystemExit(f"--url must be http://127.0.0.1:PORT (loopback only), not {url!r}")
    return f"http://{parts.hostname}:{parts.port}"
