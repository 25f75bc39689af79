"""A device kind capture has never heard of, added the way a lab adds one: a driver module and
one registry row. Here a thermometer that sends "seq,celsius" datagrams over a real UDP
socket is named in a rig file, opened, recorded and read back, and no capture module
changes for it (docs/devices.md shows the same row)."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from foxglove_schemas_protobuf.Log_pb2 import Log

from uvta.archive.reader import open_episode
from uvta.archive.schema import set_time
from uvta.capture.devices import KINDS, DeviceKind, Out, register
from uvta.capture.rig import RigFileError, parse_rig
from uvta.capture.setup import open_rig
from uvta.drivers.base import Device, Sample, SampleSink, monotonic_ns


# -- the driver module a lab would write -----------------------------------------------------
@dataclass(frozen=True)
class ThermoSection:
    """[thermo]: a thermometer sending "seq,celsius" UDP datagrams to `port` on this host."""

    port: int = 9870
    latency_us: int = 0


@dataclass(frozen=True)
class ThermoReading:
    celsius: float


class ThermoDriver(Device):
    device_clock = "none"  # no clock of its own: the arrival time is all there is

    def __init__(self, section: ThermoSection, stream: str = "thermo") -> None:
        super().__init__(stream)
        self.port = section.port
        self._sock: socket.socket | None = None

    def _open(self, sink: SampleSink) -> list[tuple[str, Callable[[], None]]]:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", self.port))
        self._sock.settimeout(0.1)
        self._note(state="running")

        def loop() -> None:
            while not self._stop_event.is_set():
                try:
                    data = self._sock.recv(64)  # type: ignore[union-attr]
                except TimeoutError:
                    continue
                seq, celsius = data.decode().split(",")
                sample = Sample(
                    self.stream, int(seq), None, monotonic_ns(), ThermoReading(float(celsius))
                )
                with self._lock:
                    self._health.received += 1
                sink(sample)

        return [("thermo", loop)]

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()


def thermo_messages(_builder: Any, sample: Sample, time_ns: int) -> Iterator[Out]:
    m = Log(level=Log.INFO, name="thermo", message=f"{sample.payload.celsius:.2f}")
    set_time(m.timestamp, time_ns)
    yield Out("/thermo/celsius", m)


# -- the one registry row ------------------------------------------------------------------
THERMO = DeviceKind(
    "thermo", ThermoSection, ThermoDriver, ThermoReading, thermo_messages, where=("port",)
)


@pytest.fixture
def thermo() -> Iterator[DeviceKind]:
    register(THERMO)
    yield THERMO
    del KINDS["thermo"]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_registered_kind_is_a_rig_section_a_device_and_a_topic(thermo, tmp_path: Path) -> None:
    port = _free_port()
    rig = parse_rig(f"[thermo]\nport = {port}\n", "lab.toml")
    session = open_rig(rig)
    assert [d.stream for d in session.devices] == ["thermo"]
    assert session.where("thermo") == f"thermo ({port})"
    rec = session.recorder(None)
    sent = [20.0 + i / 8 for i in range(40)]
    try:
        rec.start()
        rec.start_episode(tmp_path / "ep.mcap", {"uvta.session": {"task": "t"}})
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for i, c in enumerate(sent):
                tx.sendto(f"{i},{c}".encode(), ("127.0.0.1", port))
                time.sleep(0.005)
        deadline = time.monotonic() + 10
        while session.devices[0].health().received < len(sent) and time.monotonic() < deadline:
            time.sleep(0.05)
        rec.drain()
        summary = rec.stop_episode()
    finally:
        rec.close()
        session.close()
    ep = open_episode(tmp_path / "ep.mcap")
    got = [float(m.message.message) for m in ep.messages(["/thermo/celsius"])]
    assert got == pytest.approx(sent, abs=0.005)
    assert ep.topics()["/thermo/celsius"].schema == "foxglove.Log"
    assert summary.streams["thermo"].samples == len(sent) and not summary.faults


def test_an_unregistered_kind_is_an_unknown_section() -> None:
    with pytest.raises(RigFileError, match=r"unknown section \[thermo\]; known sections: \[fsr\]"):
        parse_rig("[thermo]\nport = 1\n", "lab.toml")


def test_a_kind_may_not_take_another_kinds_name(thermo) -> None:
    with pytest.raises(ValueError, match="another kind's"):
        register(DeviceKind("camera", ThermoSection, ThermoDriver, ThermoReading, thermo_messages))


PLUGIN = """
from dataclasses import dataclass

from uvta.capture.devices import DeviceKind, register


@dataclass(frozen=True)
class HygroSection:
    port: int = 9871
    latency_us: int = 0


@dataclass(frozen=True)
class HygroReading:
    percent: float


register(DeviceKind("hygro", HygroSection, lambda s, st: None, HygroReading, lambda *a: iter(())))
"""


def test_a_package_registers_its_kind_through_the_entry_point_group(tmp_path, monkeypatch) -> None:
    """As pytest finds its plugins: an installed distribution names its device module in the
    `uvta.devices` group, and capture imports it; the rig file then has its section."""
    from uvta.capture.devices import PLUGINS, load_plugins

    (tmp_path / "uvta_hygro.py").write_text(PLUGIN)
    info = tmp_path / "uvta_hygro-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: uvta-hygro\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{PLUGINS}]\nhygro = uvta_hygro\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        load_plugins()
        assert parse_rig("[hygro]\nport = 5\n").devices["hygro"].port == 5
    finally:
        KINDS.pop("hygro", None)
