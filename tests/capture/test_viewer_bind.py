"""The served web viewer listens on loopback only unless --bind names another address, and
then says in one line that it has no authentication; --port picks the page's port. Where it
listens is read from the kernel's own socket table (/proc/net/tcp)."""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from uvta.archive.schema import FsrSample
from uvta.archive.topics import FSR
from uvta.archive.writer import EpisodeWriter
from uvta.capture import review
from uvta.capture.viewer import ViewerServer

pytestmark = pytest.mark.skipif(
    not Path("/proc/net/tcp").is_file(), reason="needs Linux's /proc/net/tcp"
)


def _listening(port: int) -> set[str]:
    """Local IPv4 addresses (dotted) listening on `port`, from /proc/net/tcp."""
    out = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        addr, p = local.split(":")
        if int(p, 16) == port and state == "0A":  # TCP_LISTEN
            out.add(socket.inet_ntoa(bytes.fromhex(addr)[::-1]))
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_server_listens_on_loopback_only_by_default() -> None:
    server = ViewerServer(web_port=_free_port())
    try:
        assert _listening(server.web_port) == {"127.0.0.1"}
        assert _listening(server.grpc_port) == {"127.0.0.1"}
        assert server.no_auth_line() == ""
        assert server.web_url.startswith(f"http://127.0.0.1:{server.web_port}/")
    finally:
        server.close()


def _episode(path: Path) -> Path:
    w = EpisodeWriter(path)
    w.add_metadata("uvta.session", {"task": "t", "episode_id": path.stem})
    for i in range(50):
        w.write(FSR, FsrSample(seq=i, counts=[i] * 20), 10**18 + i * 10**6, 10**18 + i * 10**6)
    w.close()
    return path


def test_bind_to_all_addresses_says_there_is_no_authentication(tmp_path: Path) -> None:
    port = _free_port()
    cmd = [
        sys.executable,
        "-m",
        "uvta.capture.review",
        str(_episode(tmp_path / "a.mcap")),
        "--web",
        "--port",
        str(port),
        "--bind",
        "0.0.0.0",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stderr is not None
        line = proc.stdout.readline()
        assert re.search(rf"open http://\S+:{port}/", line), line
        assert _listening(port) == {"0.0.0.0"}
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
        err = proc.stderr.read().strip().splitlines()
        assert len(err) == 1 and "no authentication" in err[0] and "SSH" in err[0], err
    finally:
        proc.kill()
        proc.wait()


def test_port_mistakes_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ep = str(_episode(tmp_path / "a.mcap"))
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        for argv, words in (
            ([ep, "--web", "--port", str(taken)], f"--port {taken}: cannot listen"),
            ([ep, "--port", "9000", "--save", str(tmp_path / "a.rrd")], "go with --web"),
            ([ep, "--web", "--port", "70000"], "1 to 65535"),
            ([ep, "--web", "--bind", "300.1.2.3"], "--bind 300.1.2.3"),
        ):
            assert review.main(argv) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and words in err[0], err
