"""Exoskeleton CAN codec: SYNC, TPDO1 and heartbeat frames, and the encoder calibration.

Wire protocol (docs/protocols.md, "Exoskeleton"): the host sends SYNC (COB-ID 0x080, one
byte: the CANopen SYNC counter, 1..240 then back to 1); each node n answers TPDO1 on 0x180+n
with byte 0 = the counter it latched and bytes 1-7 = a 56-bit little-endian integer of four
14-bit counts. Nodes send a heartbeat on 0x700+n at 1 Hz. Node n carries joints 4(n-1).. in
Sharpa order.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from uvta.drivers.base import DeviceError
from uvta.tomlsection import read_toml

SYNC_ID = 0x080
TPDO1_BASE = 0x180
HEARTBEAT_BASE = 0x700
NODES = (1, 2, 3, 4, 5, 6)
N_JOINTS = 22
COUNTS_PER_TURN = 1 << 14
SYNC_COUNTER_MAX = 240  # CANopen "synchronous counter overflow value": counts 1..240
NMT_OPERATIONAL = 0x05
NMT_STATES = {0x00: "boot-up", 0x04: "stopped", 0x05: "operational", 0x7F: "pre-operational"}
_MASK14 = COUNTS_PER_TURN - 1
_RAD_PER_COUNT = 2.0 * math.pi / COUNTS_PER_TURN


def wrap_angle(x: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to (-pi, pi]."""
    return math.pi - np.mod(math.pi - np.asarray(x, dtype=np.float64), 2.0 * math.pi)


_COUNT_ANGLE = wrap_angle(np.arange(COUNTS_PER_TURN) * _RAD_PER_COUNT)  # count -> wrapped rad


def node_joints(node: int) -> range:
    """Joint indices (Sharpa order) carried by encoder node `node` (1..6)."""
    if node not in NODES:
        raise ValueError(f"node {node} is not an encoder node; expected 1..6")
    first = 4 * (node - 1)
    return range(first, min(first + 4, N_JOINTS))


def pack_counts(counts: Sequence[int]) -> bytes:
    """The 7-byte little-endian field holding up to four 14-bit counts (missing slots are 0)."""
    if len(counts) > 4:
        raise ValueError(f"a TPDO holds at most 4 counts, got {len(counts)}")
    value = 0
    for k, c in enumerate(counts):
        if not 0 <= c <= _MASK14:
            raise ValueError(f"count {c} in slot {k} is outside 0..16383")
        value |= int(c) << (14 * k)
    return value.to_bytes(7, "little")


def unpack_counts(field7: bytes) -> tuple[int, int, int, int]:
    """The four 14-bit counts of a 7-byte TPDO field."""
    v = int.from_bytes(field7[:7], "little")
    return v & _MASK14, (v >> 14) & _MASK14, (v >> 28) & _MASK14, (v >> 42) & _MASK14


def pack_pdo(counter: int, counts: Sequence[int]) -> bytes:
    """The 8 data bytes of a TPDO1: SYNC counter, then the packed counts."""
    if not 0 <= counter <= 255:
        raise ValueError(f"SYNC counter {counter} does not fit one byte")
    return bytes((counter,)) + pack_counts(counts)


def unpack_pdo(data: bytes | bytearray) -> tuple[int, tuple[int, int, int, int]]:
    """(SYNC counter, four counts) of a TPDO1 payload; ValueError unless it is 8 bytes."""
    if len(data) != 8:
        raise ValueError(f"TPDO1 carries 8 bytes, got {len(data)}")
    return data[0], unpack_counts(bytes(data[1:8]))


def next_sync_counter(counter: int) -> int:
    """The SYNC counter after `counter` (1..240, wrapping back to 1)."""
    return counter % SYNC_COUNTER_MAX + 1


def sync_message(counter: int) -> can.Message:
    """The SYNC frame carrying `counter`."""
    return can.Message(arbitration_id=SYNC_ID, data=bytes((counter,)), is_extended_id=False)


def pdo_message(node: int, counter: int, counts: Sequence[int]) -> can.Message:
    """The TPDO1 frame of `node` answering the SYNC with `counter`."""
    return can.Message(
        arbitration_id=TPDO1_BASE + node, data=pack_pdo(counter, counts), is_extended_id=False
    )


def heartbeat_message(node: int, state: int = NMT_OPERATIONAL) -> can.Message:
    """The heartbeat frame of `node` reporting NMT `state`."""
    return can.Message(
        arbitration_id=HEARTBEAT_BASE + node, data=bytes((state,)), is_extended_id=False
    )


def decode_heartbeat(data: bytes | bytearray) -> int:
    """The NMT state byte of a heartbeat (the toggle bit 7 is masked off)."""
    if len(data) < 1:
        raise ValueError("a heartbeat carries one byte, got none")
    return data[0] & 0x7F


@dataclass(eq=False)
class ExoCalibration:
    """Per-joint encoder zero offsets (rad) and directions (+1/-1), Sharpa order."""

    zero: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))
    direction: np.ndarray = field(default_factory=lambda: np.ones(N_JOINTS))

    def __post_init__(self) -> None:
        self.zero = _checked_zero(self.zero, "zero")
        self.direction = _checked_direction(self.direction, "direction")

    def angles(self, counts: np.ndarray) -> np.ndarray:
        """Joint angles (rad) of 22 raw counts."""
        return self.direction * (_COUNT_ANGLE[np.asarray(counts, dtype=np.intp)] - self.zero)

    def counts(self, angles: np.ndarray) -> np.ndarray:
        """The 22 counts (uint16) that read as `angles`, to the nearest count."""
        raw = self.direction * np.asarray(angles, dtype=np.float64) + self.zero
        return (np.rint(raw / _RAD_PER_COUNT).astype(np.int64) % COUNTS_PER_TURN).astype(np.uint16)

    @classmethod
    def load(cls, path: str | Path) -> ExoCalibration:
        """Read a calibration TOML file (`zero`, `direction`, optional `joints`)."""
        where = f"calibration={path}"
        doc, _ = read_toml(
            Path(path), lambda why: DeviceError("exo", where, why, "give the exo calibration TOML")
        )
        return cls.from_section(doc, where)

    @classmethod
    def from_section(cls, doc: Mapping[str, Any], where: str) -> ExoCalibration:
        """The calibration in a parsed TOML file or a rig calibration's `exo` section."""
        joints = doc.get("joints")
        if joints is not None and tuple(joints) != _joint_names():
            raise DeviceError(
                "exo", where, "joints differ from the Sharpa reference order",
                "list uvta.hand.JOINT_NAMES in order, or leave 'joints' out",
            )  # fmt: skip
        for key in ("zero", "direction"):
            if key not in doc:
                raise DeviceError("exo", where, f"no '{key}' array", f"add {key} = [22 values]")
        try:
            return cls(zero=doc["zero"], direction=doc["direction"])
        except ValueError as e:
            raise DeviceError(
                "exo", where, str(e), "give one value per joint, Sharpa order"
            ) from None

    def toml_text(self) -> str:
        """This calibration as the TOML text `load` reads back exactly."""
        names = ", ".join(f'"{n}"' for n in _joint_names())
        zero = ", ".join(repr(float(z)) for z in self.zero)
        direction = ", ".join(str(int(d)) for d in self.direction)
        return (
            "# Exoskeleton encoder calibration:\n"
            "# angle = direction * (wrap(count / 16384 * 2 pi) - zero), Sharpa joint order.\n"
            f"joints = [{names}]\nzero = [{zero}]  # rad\ndirection = [{direction}]\n"
        )

    def dump(self, path: str | Path) -> None:
        """Write this calibration as a TOML file `load` reads back exactly."""
        Path(path).write_text(self.toml_text())


def _joint_names() -> tuple[str, ...]:
    from uvta.hand import JOINT_NAMES

    return JOINT_NAMES


def _checked_zero(values: Any, name: str) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 22 numbers") from None
    if arr.shape != (N_JOINTS,):
        raise ValueError(f"{name} has shape {arr.shape}, expected ({N_JOINTS},)")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise ValueError(f"{name}[{bad[0]}] is {arr[bad[0]]}, expected a finite angle")
    return arr


def _checked_direction(values: Any, name: str) -> np.ndarray:
    arr = _checked_zero(values, name)
    bad = np.flatnonzero(np.abs(arr) != 1.0)
    if bad.size:
        raise ValueError(f"{name}[{bad[0]}] is {arr[bad[0]]:g}, expected +1 or -1")
    return arr
