"""Rerun viewers: a local native one, a server on 127.0.0.1 (gRPC + web viewer; another
address only when named), or any by URL.

The SDK's own `serve_grpc` and `serve_web_viewer` listen on every interface; the viewer
binary that ships with rerun-sdk takes `--bind`, so serving runs it as a child process, which
also keeps the server's buffering out of the recording process.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import socket
import subprocess
import tempfile
import time
import urllib.parse
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from uvta.capture.rerun_log import APP_ID


class ViewerError(RuntimeError):
    """The viewer could not be started or reached: one line with a fix."""


def new_recording(recording_id: str, name: str) -> rr.RecordingStream:
    """A recording of the `uvta` application on the capture-time timeline only."""
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id, make_default=False)
    rec.set_log_time_enabled(False)  # the capture time is the one clock that matters
    rec.set_log_tick_enabled(False)
    rec.send_recording_name(name)
    return rec


def rerun_binary() -> str:
    """The viewer executable that ships with rerun-sdk."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or not spec.submodule_search_locations:
        raise ViewerError("rerun-sdk: its viewer (rerun_cli) is missing; reinstall rerun-sdk")
    return str(Path(next(iter(spec.submodule_search_locations))) / "rerun")


def has_display() -> bool:
    """Whether a local window can be opened (X11 or Wayland)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def spawn_viewer(rec: rr.RecordingStream, bp: rrb.Blueprint, port: int = 9876) -> str:
    """Start (or reuse) a local native viewer and stream to it; returns its URL."""
    rr.spawn(
        port=port,
        memory_limit="25%",  # drop the oldest data first over a long session (default 75%)
        default_blueprint=bp,
        executable_path=rerun_binary(),
        recording=rec,
    )
    rec.send_blueprint(bp)
    return f"rerun+http://127.0.0.1:{port}/proxy"


def check_viewer_url(url: str) -> str:
    """`url` if it names a Rerun viewer's gRPC endpoint, else a one-line ViewerError."""
    if not url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        raise ViewerError(f"{url}: not a Rerun viewer URL; use rerun+http://HOST:PORT/proxy")
    return url


def viewer_reachable(url: str, timeout_s: float = 0.3) -> bool:
    """Whether something accepts connections at a viewer URL's host and port."""
    parts = urllib.parse.urlsplit(url.replace("rerun+", "", 1).replace("rerun://", "https://"))
    port = parts.port or (443 if parts.scheme == "https" else 80)
    try:
        with socket.create_connection((parts.hostname or "127.0.0.1", port), timeout_s):
            return True
    except OSError:
        return False


def connect_viewer(rec: rr.RecordingStream, url: str, bp: rrb.Blueprint) -> None:
    """Stream to a running viewer or server, e.g. rerun+http://127.0.0.1:9876/proxy."""
    rec.connect_grpc(check_viewer_url(url), default_blueprint=bp)
    rec.send_blueprint(bp)


LOOPBACK = "127.0.0.1"
NO_AUTH = (
    "the viewer has no authentication: anyone who can reach {addr} sees the data; "
    "SSH port forwarding to a loopback viewer is the safe way in from another machine"
)


def _free_port(preferred: int, bind: str = LOOPBACK, exact: bool = False) -> int:
    for port in (preferred,) if exact else (preferred, 0):
        with socket.socket(socket.AF_INET6 if ":" in bind else socket.AF_INET) as s:
            try:
                s.bind((bind, port))
            except OSError as e:
                if exact:
                    raise ViewerError(
                        f"--port {port}: cannot listen on {bind}:{port} ({e.strerror}); "
                        "choose another port"
                    ) from None
                continue
            return s.getsockname()[1]
    raise ViewerError(f"no free TCP port on {bind}; close other viewers")


def _reach_host(bind: str) -> str:
    """The host a browser names to reach a server bound to `bind`."""
    if bind in ("0.0.0.0", "::", ""):
        return socket.gethostname()
    return f"[{bind}]" if ":" in bind else bind


class ViewerServer:
    """A Rerun gRPC server and web viewer, in a child process, on 127.0.0.1 only unless
    another address is named (`bind`: the viewer has no authentication)."""

    def __init__(
        self,
        grpc_port: int = 9876,
        web_port: int = 9090,
        memory: str = "2GiB",
        bind: str = LOOPBACK,
        exact_port: bool = False,
    ) -> None:
        try:
            socket.getaddrinfo(bind, None, flags=socket.AI_NUMERICHOST)
        except OSError:
            raise ViewerError(f"--bind {bind}: not an address; give an IP address of this "
                              f"machine, e.g. {LOOPBACK}") from None  # fmt: skip
        self.bind = bind
        self.host = _reach_host(bind)
        self.web_port = _free_port(web_port, bind, exact_port)
        self.grpc_port = _free_port(grpc_port if grpc_port != self.web_port else 0, bind)
        # The SDK's own serve_grpc/serve_web_viewer listen on every interface; the viewer
        # binary takes --bind, and a child process keeps the buffering out of the recorder.
        cmd = [
            rerun_binary(),
            "--serve-web",
            "--bind", bind,
            "--port", str(self.grpc_port),
            "--web-viewer-port", str(self.web_port),
            "--server-memory-limit", memory,
        ]  # fmt: skip
        self._log = tempfile.TemporaryFile()  # noqa: SIM115 - its log; a pipe could fill
        self._proc = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self._log
        )
        self._wait_listening(self.grpc_port)
        self._wait_listening(self.web_port)

    @property
    def grpc_url(self) -> str:
        """Where an SDK or a native viewer connects."""
        return f"rerun+http://{self._local}:{self.grpc_port}/proxy"

    @property
    def _local(self) -> str:  # where this process reaches the server
        return LOOPBACK if self.bind in ("0.0.0.0", "::", "") else self.host

    @property
    def web_url(self) -> str:
        """The web viewer page, already pointed at the gRPC server."""
        grpc = urllib.parse.quote(f"rerun+http://{self.host}:{self.grpc_port}/proxy", safe="")
        return f"http://{self.host}:{self.web_port}/?url={grpc}"

    def no_auth_line(self) -> str:
        """One line for the user when the server listens beyond loopback, else ""."""
        if self.bind == LOOPBACK:
            return ""
        return NO_AUTH.format(addr=f"{self.bind} ports {self.web_port} and {self.grpc_port}")

    def _wait_listening(self, port: int, timeout_s: float = 15.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                self._log.seek(0)
                err = self._log.read().decode(errors="replace")
                last = err.strip().splitlines()[-1:] or ["no output"]
                raise ViewerError(f"rerun viewer server exited ({last[0]}); check rerun-sdk")
            with (
                contextlib.suppress(OSError),
                socket.create_connection((self._local.strip("[]"), port), timeout=0.2),
            ):
                return
            time.sleep(0.05)
        self.close()
        raise ViewerError(f"rerun viewer server did not listen on {self.bind}:{port} in time")

    def close(self) -> None:
        """Stop the server (viewers lose the data it buffered); safe twice."""
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=5)
        with contextlib.suppress(OSError):
            self._log.close()
