"""What an episode's QA page plots, gathered in one pass over its messages.

The episode is read through `uvta.archive.reader` only; the arrays here are on seconds from
the episode's start (capture time), the clock residual is arrival minus estimated capture time
(what `uvta.capture.clock` left above its fitted line, plus the device's latency).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uvta.archive.reader import Episode
from uvta.archive.topics import (
    CAMERA_IMAGE,
    DIAGNOSTICS,
    EXO,
    FSR,
    ROBOT_HAND_STATE,
    robot_deformation_topic,
)
from uvta.hand import FINGERS

THUMBNAILS = 8  # camera frames in the strip
_TACTILE = {robot_deformation_topic(f): i for i, f in enumerate(FINGERS)}


@dataclass
class DeviceSeries:
    """One device's `/diagnostics` over the episode."""

    t: list[float] = field(default_factory=list)
    dropped: list[int] = field(default_factory=list)
    offset_ms: list[float] = field(default_factory=list)
    skew_ppm: list[float] = field(default_factory=list)


@dataclass
class Fault:
    """A fault window, on seconds from the episode start."""

    stream: str
    kind: str
    start_s: float
    end_s: float
    lost: int
    text: str


@dataclass
class EpisodeData:
    """Everything the plots of one episode's page need."""

    start_ns: int
    capture_s: dict[str, np.ndarray]  # topic -> capture times, s from start
    residual_ms: dict[str, np.ndarray]  # topic -> arrival minus capture time, ms
    touch_t: np.ndarray
    touch: np.ndarray  # (n, 5): per finger, FSR counts summed over its regions (or tactile mean)
    touch_unit: str
    joints_t: np.ndarray
    joints: np.ndarray  # (n, 22) rad: exoskeleton angles, or the robot hand's measured joints
    joints_source: str
    devices: dict[str, DeviceSeries]
    faults: list[Fault]
    thumbnails: list[tuple[float, bytes]]  # (capture s, JPEG)
    milestones: tuple[str, list[str], float | None] | None  # (record, achieved, score)


def episode_start_ns(ep: Episode) -> int:
    """Epoch ns the episode starts: its summary's start, else its first message."""
    start = int(ep.summary.get("start_ns", "0") or 0)
    return start or ep.time_range()[0]


def _faults(ep: Episode, start_ns: int, from_diagnostics: dict[int, object]) -> list[Fault]:
    raw = ep.summary.get("faults")
    windows = json.loads(raw) if raw else []
    if not windows:  # a repaired episode has no summary: the windows its /diagnostics sent
        windows = [
            {
                "stream": w.stream,
                "kind": w.kind,
                "lost": w.lost,
                "message": w.message,
                "state": w.state,
                "start_ns": w.start.seconds * 10**9 + w.start.nanos,
                "end_ns": w.end.seconds * 10**9 + w.end.nanos,
            }
            for w in from_diagnostics.values()  # type: ignore[attr-defined]
        ]
    out = []
    for w in windows:
        text = w.get("message") or w.get("state") or ""
        out.append(
            Fault(
                w["stream"],
                w["kind"],
                (w["start_ns"] - start_ns) / 1e9,
                (w["end_ns"] - start_ns) / 1e9,
                int(w.get("lost", 0)),
                text,
            )
        )
    return out


def _milestones(ep: Episode) -> tuple[str, list[str], float | None] | None:
    for name in ("uvta.rollout", "uvta.demonstration"):
        rec = ep.metadata.get(name)
        if rec is not None and "milestones" in rec:
            achieved = [m for m in rec["milestones"].split(";") if m]
            score = float(rec["score"]) if rec.get("score") else None
            return name.split(".")[1], achieved, score
    return None


def gather(ep: Episode) -> EpisodeData:
    """Read every message of `ep` once; raises ArchiveError where it is damaged."""
    start_ns = episode_start_ns(ep)
    topics = ep.topics()
    n_cam = topics[CAMERA_IMAGE].count if CAMERA_IMAGE in topics else 0
    want = set(np.linspace(0, n_cam - 1, min(THUMBNAILS, n_cam)).round().astype(int).tolist())
    pub: dict[str, list[int]] = {}
    arrive: dict[str, list[int]] = {}
    touch_t: list[int] = []
    touch: list[Any] = []  # the 20 FSR counts of each sample, summed per finger at the end
    tactile: dict[int, list[float]] = {}  # robot: capture ns -> per-finger mean deformation
    joints_t: list[int] = []
    joints: list[Any] = []
    devices: dict[str, DeviceSeries] = {}
    windows: dict[int, object] = {}
    thumbs: list[tuple[float, bytes]] = []
    cam = 0
    for m in ep.messages():
        topic, msg = m.topic, m.message
        times = pub.get(topic)
        if times is None:
            times = pub[topic] = []
            arrive[topic] = []
        times.append(m.publish_time_ns)
        arrive[topic].append(m.log_time_ns)
        if topic == FSR:
            if len(msg.counts) == 20:
                touch_t.append(m.publish_time_ns)
                touch.append(msg.counts)
        elif topic == EXO:
            if len(msg.angles) == 22:
                joints_t.append(m.publish_time_ns)
                joints.append(msg.angles)
        elif topic == ROBOT_HAND_STATE:
            if len(msg.positions) == 22:
                joints_t.append(m.publish_time_ns)
                joints.append(msg.positions)
        elif m.topic in _TACTILE:
            row = tactile.setdefault(m.publish_time_ns, [np.nan] * 5)
            row[_TACTILE[m.topic]] = float(np.frombuffer(msg.data, np.uint8).mean())
        elif m.topic == CAMERA_IMAGE:
            if cam in want:
                thumbs.append(((m.publish_time_ns - start_ns) / 1e9, bytes(msg.data)))
            cam += 1
        elif m.topic == DIAGNOSTICS:
            t = (m.publish_time_ns - start_ns) / 1e9
            for d in msg.devices:
                s = devices.setdefault(d.name, DeviceSeries())
                s.t.append(t)
                s.dropped.append(int(d.dropped))
                s.offset_ms.append(d.clock_offset_ns / 1e6)
                s.skew_ppm.append(d.clock_skew_ppm)
            for w in msg.faults:
                windows[w.id] = w
    touch_unit = "FSR counts (sum of 4 regions)"
    fingers = np.asarray(touch, float).reshape(-1, 5, 4).sum(axis=2)
    if not touch and tactile:
        touch_t = sorted(tactile)
        fingers = np.asarray([tactile[t] for t in touch_t], float).reshape(-1, 5)
        touch_unit = "mean deformation (0-255)"
    names = sorted(pub)
    return EpisodeData(
        start_ns=start_ns,
        capture_s={k: (np.asarray(pub[k], np.int64) - start_ns) / 1e9 for k in names},
        residual_ms={
            k: (np.asarray(arrive[k], np.int64) - np.asarray(pub[k], np.int64)) / 1e6 for k in names
        },
        touch_t=(np.asarray(touch_t, np.int64) - start_ns) / 1e9,
        touch=fingers,
        touch_unit=touch_unit,
        joints_t=(np.asarray(joints_t, np.int64) - start_ns) / 1e9,
        joints=np.asarray(joints, float).reshape(-1, 22),
        joints_source="robot hand (measured)" if ROBOT_HAND_STATE in pub else "exoskeleton",
        devices=devices,
        faults=_faults(ep, start_ns, windows),
        thumbnails=thumbs,
        milestones=_milestones(ep),
    )
