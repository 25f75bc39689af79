"""Faults injected through the emulators while one simulated episode records.

One 16 s episode, faults on a timeline (seconds from the episode start), each through the
device's real channel:

- 0.7: the FSR cable is pulled for 2 s (the pty closes, a new one appears under the same path).
- 3.6: 1% of the FSR wire bytes get a bit flipped for 0.9 s, then a 2000-byte garbage burst and a
  half frame (and the driver's first read at start began mid-frame).
- 4.5: exo node 3 goes silent for 1 s; the camera stalls for 1 s; the wrist tracker loses
  tracking for 2 s.
- 7.5: the slcan adapter passes on three mangled frames and a PDO arrives twice; three
  truncated JPEGs.
- 8.5: the tracker child is SIGKILLed.
- ~8.5-11 (13 s after the board starts): the FSR board's u16 seq and u32 microsecond counters wrap.
- 12.0: both cores are busy for 3 s (two busy-loop processes; the 10 s load runs in
  `tools/bench/soak.py`).

CAN error frames, which python-can's slcan cannot carry, go over a python-can `virtual` bus in
a short exo-only episode of their own. Each test checks its fault: the recorder kept going,
the other streams recorded straight through, every sample the recorder received is in the
file, and what went missing is a fault window (what, when, how many samples) in
`/diagnostics` and in `uvta.summary`, with the episode marked degraded. SIGINT, SIGTERM and
SIGKILL mid-episode are in `test_recording.py`.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_recording import unwrap, wait_for

from uvta.archive.reader import open_episode
from uvta.archive.topics import (
    CAMERA_IMAGE,
    DIAGNOSTICS,
    EXO,
    FSR,
    tracker_pose_topic,
    tracker_raw_topic,
)
from uvta.capture.faults import FaultWindow
from uvta.capture.summary import EpisodeSummary
from uvta.drivers.base import Sample
from uvta.drivers.camera import jpeg_problem
from uvta.drivers.tracker_replay import read_pose_file
from uvta.sim.camera_emulator import write_mjpg_video
from uvta.sim.fsr_emulator import DELIVERED, UNPLUGGED
from uvta.sim.rig import SimOptions, open_sim

MS, S = 1_000_000, 1_000_000_000
EPISODE_S = 16.0
WRAP_AT_S = 13.0  # after the board starts: seq and the us clock wrap mid-episode
TOPIC = {
    "fsr": FSR,
    "exo": EXO,
    "camera/wrist": CAMERA_IMAGE,
    "tracker/reference": tracker_raw_topic("reference"),
    "tracker/wrist": tracker_raw_topic("wrist"),
}


@dataclass
class Faulted:
    """The episode, what the recorder received and what the emulators sent."""

    path: Path
    summary: EpisodeSummary
    offset: int  # epoch ns = monotonic ns + offset
    start_ns: int  # episode start, monotonic
    faults: dict[str, tuple[int, int]]  # name -> (start, end) monotonic ns
    received: dict[str, list[int]]  # stream -> seqs handed to the recorder's sink
    rows: dict[str, list[tuple[int, int, Any]]]  # topic -> (log, publish, message)
    metadata: dict[str, dict[str, str]]
    fsr_sent: np.ndarray = field(repr=False)
    exo_log: Any = field(repr=False)
    camera_log: list = field(repr=False)
    poses: Any = field(repr=False)
    exo_stats: dict[str, Any] = field(default_factory=dict)

    def seqs(self, stream: str) -> np.ndarray:
        """The seq of each of a stream's messages (a camera frame's: its emulator counter,
        found by its capture time, which is the driver's seq)."""
        if stream == "camera/wrist":
            counter = {f.capture_ns: f.counter for f in self.camera_log}
            return np.array([counter[int(t)] for t in self.capture(stream)], dtype=np.int64)
        return np.array([m.seq for _, _, m in self.rows[TOPIC[stream]]], dtype=np.int64)

    def capture(self, stream: str) -> np.ndarray:
        """Capture times of a stream's messages, monotonic ns."""
        return np.array([p for _, p, _ in self.rows[TOPIC[stream]]], dtype=np.int64) - self.offset

    def windows(self, stream: str, kind: str = "samples") -> list[FaultWindow]:
        return [w for w in self.summary.faults if w.stream == stream and w.kind == kind]

    def covering(self, stream: str, name: str, inset_s: float = 0.1) -> list[FaultWindow]:
        """`stream`'s sample windows that cover fault `name` (less `inset_s` at each end) and
        begin no earlier than 0.5 s before it (a window also holds any loss within 0.5 s
        of it, such as a CPU-starved reader's, so its end is not bounded here)."""
        a, b = self.faults[name]
        a, b = a + self.offset, b + self.offset
        lo, hi = a + inset_s * S, max(a + inset_s * S, b - inset_s * S)
        return [w for w in self.windows(stream) if a - S // 2 <= w.start_ns <= lo <= hi <= w.end_ns]

    def within(self, w: FaultWindow, name: str, before_s: float, after_s: float) -> bool:
        """Whether window `w` lies within fault `name`, widened by the margins."""
        a, b = self.faults[name]
        lo, hi = a - before_s * S + self.offset, b + after_s * S + self.offset
        return lo <= w.start_ns and w.end_ns <= hi


def busy(seconds: float) -> list[subprocess.Popen]:
    """Two processes spinning on the CPU for `seconds` (both cores busy)."""
    code = f"import time\nend = time.monotonic() + {seconds}\nwhile time.monotonic() < end: pass"
    return [subprocess.Popen([sys.executable, "-c", code]) for _ in range(2)]


@pytest.fixture(scope="module")
def faulted(tmp_path_factory: pytest.TempPathFactory) -> Faulted:
    out = tmp_path_factory.mktemp("faults")
    # a small MJPG loop through OpenCV: the camera costs the recorder no rendering
    avi = out / "camera.avi"
    frames = [np.full((240, 320, 3), (8 * k) % 256, np.uint8) for k in range(30)]
    for k, img in enumerate(frames):
        img[:, (10 * k) % 320 :][:, :20] = 255
    write_mjpg_video(avi, frames, 30.0)
    options = SimOptions(
        camera=str(avi),
        fsr_seq_start=65536 - int(WRAP_AT_S * 1000),
        fsr_offset_us=2**32 - int((WRAP_AT_S + 0.5) * 1e6),
        fsr_half_frame_at_start=True,
    )
    session = open_sim(options)
    sim = session.sim
    assert sim is not None
    rec = session.recorder(session.calibration, retarget=False)
    received: dict[str, list[int]] = {}
    inner_sink = rec.sink

    def tap(sample: Sample) -> None:  # what the drivers hand the recorder, as they do
        received.setdefault(sample.stream, []).append(sample.seq)
        inner_sink(sample)

    rec.sink = tap  # type: ignore[method-assign]
    tracker = next(d for d in session.devices if d.stream == "tracker")
    faults: dict[str, tuple[int, int]] = {}
    path = out / "faulted.mcap"
    load: list[subprocess.Popen] = []
    try:
        rec.start()
        meta = session.metadata(
            task="faults", episode_id="faulted", operator="tester", glove="blue",
            started="2026-01-01T00:00:00+00:00", calibration=session.calibration,
        )  # fmt: skip
        rec.start_episode(path, meta, session.attachments())
        t0 = time.monotonic_ns()

        def at(s: float) -> None:
            time.sleep(max(0.0, (t0 + s * S - time.monotonic_ns()) / S))

        at(0.7)
        start = sim.fsr.unplug(2.0)
        replug = sim.fsr.wait_event("replug", 10.0)
        assert replug is not None, "the FSR emulator never replugged"
        faults["fsr_unplug"] = (start, replug["end_ns"])
        at(3.6)
        now = time.monotonic_ns()
        sim.fsr.corrupt(0.01)
        at(4.5)
        sim.fsr.corrupt(0.0)
        sim.fsr.garbage(2000)
        sim.fsr.half_frame()
        faults["fsr_corrupt"] = (now, time.monotonic_ns())
        now = time.monotonic_ns()
        sim.exo.silence(3, 1.0)
        sim.camera.inject_stall(1.0)
        assert tracker.lose_tracking("wrist", 2.0)
        faults["exo_silence"] = faults["camera_stall"] = (now, now + S)
        faults["tracker_loss"] = (now, now + 2 * S)
        at(7.5)
        sim.exo.garble(3)  # the adapter passes on three mangled frames
        sim.exo.duplicate_next(2)
        sim.camera.inject_truncation(3)
        at(8.5)
        now = time.monotonic_ns()
        assert tracker.crash_child("SIGKILL")
        assert wait_for(lambda: tracker.health().extra["child_starts"] >= 2, 10.0)
        faults["tracker_crash"] = (now, time.monotonic_ns())
        at(12.0)
        now = time.monotonic_ns()
        load = busy(3.0)
        for p in load:
            p.wait(30)
        faults["load"] = (now, time.monotonic_ns())
        at(EPISODE_S)
        summary = rec.stop_episode()
        exo_stats = dict(next(d for d in session.devices if d.stream == "exo").health().extra)
        exo_log = sim.exo.log()
        rec.close()
        sent, frames = sim.fsr.sent(), list(sim.camera.log)
        poses = read_pose_file(sim.tracker_log)
    finally:
        for p in load:
            p.kill()
        rec.close()
        session.close()
    ep = open_episode(path)
    rows: dict[str, list] = {}
    for m in ep.messages():
        rows.setdefault(m.topic, []).append((m.log_time_ns, m.publish_time_ns, m.message))
    return Faulted(
        path, summary, rec.epoch_offset_ns, t0, faults, received, rows, ep.metadata,
        sent, exo_log, frames, poses, exo_stats,
    )  # fmt: skip


def final_diagnostics_windows(f: Faulted) -> dict[int, Any]:
    """Fault windows as /diagnostics last reported them, by id."""
    out: dict[int, Any] = {}
    for _, _, msg in f.rows[DIAGNOSTICS]:
        for w in msg.faults:
            out[w.id] = w
    return out


def recorded_through(f: Faulted, stream: str, fault: str, bin_ms: int = 250) -> None:
    """`stream` recorded straight through fault `fault`: samples before, after, and in every
    `bin_ms` of it (a CPU-starved reader may lose some: those are windows too)."""
    a, b = f.faults[fault]
    t = f.capture(stream)
    assert t[0] < a - 500 * MS and t[-1] > b + 500 * MS, stream
    edges = np.arange(a, max(b, a + bin_ms * MS) + 1, bin_ms * MS)  # whole bins inside it
    counts = np.histogram(t, edges)[0]
    assert (counts > 0).all(), f"{stream}: no samples in some 0.25 s of {fault}: {counts}"


# -- whatever the fault: nothing received is lost, every loss is a reported window ------------
def test_every_sample_received_is_in_the_file(faulted: Faulted) -> None:
    for stream in TOPIC:
        got = faulted.seqs(stream)
        assert (np.diff(got) > 0).all(), f"{stream}: out of order or duplicated"
        received = np.array(faulted.received[stream], dtype=np.int64)
        window = (received >= got[0]) & (received <= got[-1])
        np.testing.assert_array_equal(got, received[window], err_msg=stream)


def test_every_gap_in_the_file_is_a_reported_fault_window(faulted: Faulted) -> None:
    for stream in TOPIC:
        got, t = faulted.seqs(stream), faulted.capture(stream) + faulted.offset
        windows = faulted.windows(stream)
        gaps = np.flatnonzero(np.diff(got) > 1)
        for i in gaps:  # each missing run lies inside a window of its stream
            assert any(w.start_ns <= t[i] and t[i + 1] <= w.end_ns for w in windows), (
                f"{stream}: {got[i + 1] - got[i] - 1} samples missing at {t[i]} unreported"
            )
        assert sum(w.lost for w in windows) == int((np.diff(got) - 1).sum()), stream
        silences = np.flatnonzero(np.diff(t) > 400 * MS)  # over 0.25 s and 10 periods
        for i in silences:  # each long silence is a window too
            assert any(w.start_ns <= t[i] and t[i + 1] <= w.end_ns for w in windows), stream


def test_fault_windows_are_in_diagnostics_and_the_summary(faulted: Faulted) -> None:
    summary = faulted.metadata["uvta.summary"]
    assert summary["degraded"] == "true" and faulted.summary.degraded
    stored = json.loads(summary["faults"])
    assert int(summary["faults.count"]) == len(stored) == len(faulted.summary.faults)
    diag = final_diagnostics_windows(faulted)
    for w, s in zip(faulted.summary.faults, stored, strict=True):
        assert (s["id"], s["stream"], s["kind"], s["lost"]) == (w.id, w.stream, w.kind, w.lost)
        assert (s["start_ns"], s["end_ns"]) == (w.start_ns, w.end_ns)
        d = diag[w.id]  # the last /diagnostics word on it is the final one
        assert not d.open and (d.stream, d.kind, d.lost) == (w.stream, w.kind, w.lost)
        start = d.start.seconds * S + d.start.nanos
        assert start == w.start_ns
    lines = summary["problems"]
    assert all(w.line(faulted.summary.started_ns) in lines for w in faulted.summary.faults
               if w.degrades())  # fmt: skip


# -- 1. the FSR cable out for 2 s --------------------------------------------------------------
def missing_in(f: Faulted, stream: str, w: FaultWindow) -> np.ndarray:
    """The seqs missing from the file between the samples either side of window `w`."""
    got, t = f.seqs(stream), f.capture(stream) + f.offset
    inside = got[(t >= w.start_ns) & (t <= w.end_ns)]
    return np.setdiff1d(np.arange(inside.min(), inside.max() + 1), inside)


def test_fsr_unplug_is_one_window_of_what_the_cable_did_not_carry(faulted: Faulted) -> None:
    ws = faulted.covering("fsr", "fsr_unplug")
    assert len(ws) == 1, faulted.windows("fsr")
    w = ws[0]
    missing = missing_in(faulted, "fsr", w)
    assert w.lost == len(missing)
    sent = faulted.fsr_sent
    log_seq = unwrap(sent["seq"], 16)
    unplugged = log_seq[sent["code"] == UNPLUGGED]
    assert len(unplugged) > 1800 and np.isin(unplugged, missing).all()
    assert 1.9 < w.duration_s < 3.5, w
    assert "lost" in w.message, w.message  # the driver's word on it: the port went away
    dev = faulted.windows("fsr", "device")
    assert any(d.state == "reconnecting" and faulted.within(d, "fsr_unplug", 0.3, 1.5) for d in dev)
    for stream in ("exo", "camera/wrist", "tracker/reference"):
        recorded_through(faulted, stream, "fsr_unplug")


# -- 2. corruption, garbage and half frames ----------------------------------------------------
def test_every_intact_fsr_frame_inside_corruption_and_garbage_is_recorded(faulted: Faulted) -> None:
    sent, got = faulted.fsr_sent, faulted.seqs("fsr")
    log_seq = unwrap(sent["seq"], 16)
    inside = (log_seq >= got[0]) & (log_seq <= got[-1])
    # frames the board got out intact are all there, corrupted or not around them (but for
    # those in the old pty when the cable was pulled, or in the new one before the driver
    # reopened it: inside the unplug's window, see the unplug test)
    u0, u1 = faulted.faults["fsr_unplug"]
    unplug = (sent["true_ns"] > u0 - 500 * MS) & (sent["true_ns"] < u1 + 500 * MS)
    delivered = log_seq[inside & ~unplug & (sent["code"] == DELIVERED)]
    missing = np.setdiff1d(delivered, got)
    true = dict(zip(log_seq.tolist(), sent["true_ns"].tolist(), strict=True))
    assert not len(missing), [(s, (true[s] - faulted.start_ns) / S) for s in missing[:20]]
    a, b = faulted.faults["fsr_corrupt"]
    corrupted = inside & (sent["code"] != DELIVERED) & (sent["true_ns"] > a) & (sent["true_ns"] < b)
    assert corrupted.sum() > 100
    windows = faulted.covering("fsr", "fsr_corrupt", inset_s=0.2)
    assert len(windows) == 1, faulted.windows("fsr")
    assert windows[0].corrupt > 0 and windows[0].lost >= corrupted.sum() * 0.9
    crc = [d for _, _, m in faulted.rows[DIAGNOSTICS] for d in m.devices if d.name == "fsr"]
    assert crc[-1].crc_errors - crc[0].crc_errors >= corrupted.sum() * 0.5
    for stream in ("exo", "camera/wrist", "tracker/reference"):
        recorded_through(faulted, stream, "fsr_corrupt")


# -- 3. exo: a silent node, bus errors, a PDO twice --------------------------------------------
def test_silent_exo_node_is_a_window_and_mangled_frames_are_counted(faulted: Faulted) -> None:
    (w,) = faulted.covering("exo", "exo_silence")
    assert w.lost >= 450, w  # 1 s of 500 Hz periods
    assert "node 3" in w.message, w.message
    dev = [d for d in faulted.windows("exo", "device") if faulted.within(d, "exo_silence", 0, 1.5)]
    assert dev and "node 3" in dev[0].message and "silent" in dev[0].message
    # the mangled frames were counted and named; the duplicated PDO completed nothing twice
    assert faulted.exo_stats.get("bad_frames", 0) == 3
    extra = [d for _, _, m in faulted.rows[DIAGNOSTICS] for d in m.devices if d.name == "exo"]
    assert any(kv.key == "bad_frames" and kv.value == "3" for kv in extra[-1].extra)
    notes = faulted.windows("exo", "device")
    assert any("garbled frame" in d.message for d in notes), notes
    # the values are the nodes' own
    log, msgs = faulted.exo_log, [m for _, _, m in faulted.rows[EXO]]
    row = {int(s): i for i, s in enumerate(log.index)}
    idx = np.array([row[int(m.seq)] for m in msgs])
    assert log.complete()[idx].all()
    np.testing.assert_array_equal(np.array([list(m.counts) for m in msgs]), log.counts[idx])
    recorded_through(faulted, "fsr", "exo_silence")


# -- 4. camera: a 1 s stall, truncated JPEGs ---------------------------------------------------
def test_camera_stall_is_a_window_and_truncated_jpegs_are_kept_as_sent(faulted: Faulted) -> None:
    ws = faulted.covering("camera/wrist", "camera_stall")
    assert len(ws) == 1, faulted.windows("camera/wrist")
    dev = faulted.windows("camera/wrist", "device")
    assert any("no frame" in d.message for d in dev), dev
    rows = faulted.rows[CAMERA_IMAGE]
    truncated = [f for f in faulted.camera_log if f.fault == "truncated"]
    assert len(truncated) == 3
    by_sha = {hashlib.sha1(m.data).hexdigest(): m for _, _, m in rows}
    for f in truncated:  # in the file, byte for byte as sent, and recognisably cut
        assert f.sha1 in by_sha and jpeg_problem(by_sha[f.sha1].data)
    recorded_through(faulted, "fsr", "camera_stall")


# -- 5. trackers: tracking lost for 2 s, the child process killed -----------------------------
def test_tracker_loss_and_child_death_are_windows(faulted: Faulted) -> None:
    lost = faulted.covering("tracker/wrist", "tracker_loss")
    assert len(lost) == 1, faulted.windows("tracker/wrist")
    dev = faulted.windows("tracker", "device")
    assert any("wrist" in d.message and faulted.within(d, "tracker_loss", 0.2, 1.5) for d in dev)
    for role in ("reference", "wrist"):  # the child's death silenced both roles
        assert faulted.covering(f"tracker/{role}", "tracker_crash"), faulted.windows(role)
    assert any("died" in d.message and d.state == "reconnecting" for d in dev), dev
    # every pose the child sent is in the file, before and after its death
    poses = faulted.poses
    for role in ("reference", "wrist"):
        raw = [m for _, _, m in faulted.rows[tracker_raw_topic(role)]]
        pos = [m.pose.position for _, _, m in faulted.rows[tracker_pose_topic(role)]]
        got = [(p.x, p.y, p.z) for p in pos]
        mine = np.array([s == raw[0].serial for s in poses.serial])
        logged = [tuple(p) for p in poses.position[mine].tolist()]
        first = logged.index(got[0])  # a restarted child repeats its noise: match in order
        assert logged[first : first + len(got)] == got, role
    recorded_through(faulted, "fsr", "tracker_loss")
    recorded_through(faulted, "exo", "tracker_crash")


# -- 8. clock trouble: counters wrap, the host is loaded ---------------------------------------
def test_fsr_counters_wrap_mid_episode_without_a_loss(faulted: Faulted) -> None:
    msgs = [m for _, _, m in faulted.rows[FSR]]
    seq = np.array([m.seq for m in msgs])
    dev = np.array([m.device_time_ns for m in msgs])
    assert seq[0] < 65536 < seq[-1], "the u16 seq did not wrap inside the episode"
    assert dev[0] < 2**32 * 1000 < dev[-1], "the u32 us clock did not wrap inside the episode"
    assert (np.diff(dev) > 0).all()
    t = faulted.capture("fsr")
    wrap = t[np.searchsorted(seq, 65536)]
    near = [w for w in faulted.windows("fsr")
            if w.start_ns - 300 * MS < wrap + faulted.offset < w.end_ns + 300 * MS]  # fmt: skip
    assert not near, (near, faulted.fsr_sent["code"][np.isin(unwrap(faulted.fsr_sent["seq"], 16),
                      missing_in(faulted, "fsr", near[0]))])  # fmt: skip
    # capture time runs on through both wraps: no clock restart
    fsr = [d for _, _, m in faulted.rows[DIAGNOSTICS] for d in m.devices if d.name == "fsr"]
    assert fsr[-1].clock_resets == fsr[0].clock_resets


def test_a_loaded_host_keeps_every_stream_recording(faulted: Faulted) -> None:
    for stream in ("fsr", "exo", "camera/wrist", "tracker/reference", "tracker/wrist"):
        recorded_through(faulted, stream, "load", bin_ms=1000)
    # frames the board got out under load were all read and written (FIFO overflows, if
    # any, are frames it never sent, and windows of their own: see the gap test)
    a, b = faulted.faults["load"]
    sent = faulted.fsr_sent
    during = (sent["true_ns"] > a) & (sent["true_ns"] < b) & (sent["code"] == DELIVERED)
    assert np.isin(unwrap(sent["seq"], 16)[during], faulted.seqs("fsr")).all()
    assert not [w for w in faulted.summary.faults if w.kind == "recorder"]


def test_can_error_frames_and_a_doubled_pdo_are_noted_and_lose_nothing(tmp_path: Path) -> None:
    """The exoskeleton alone on a python-can `virtual` bus: three bus error frames and one PDO
    sent twice while an episode records."""
    from uvta.capture.messages import MessageBuilder
    from uvta.capture.recorder import Recorder
    from uvta.drivers.exo import ExoConfig, ExoDriver
    from uvta.sim.exo_emulator import EncoderNodes

    channel = f"faults-{id(tmp_path)}"
    nodes = EncoderNodes.on_virtual(channel).start()
    driver = ExoDriver(ExoConfig(interface="virtual", channel=channel))
    rec = Recorder([driver], MessageBuilder(np.eye(4), np.eye(4)))
    try:
        rec.start()
        rec.start_episode(tmp_path / "exo.mcap", {"uvta.session": {"task": "faults"}})
        time.sleep(0.5)
        for _ in range(3):
            nodes.send_error_frame(0x080)
        nodes.duplicate_next(2)
        time.sleep(1.0)
        summary = rec.stop_episode()
    finally:
        rec.close()
        nodes.stop()
    ep = open_episode(tmp_path / "exo.mcap")
    seqs = np.array([m.message.seq for m in ep.messages([EXO])])
    assert (np.diff(seqs) > 0).all() and len(seqs) > 500
    notes = [w for w in summary.faults if w.kind == "device"]
    assert any("bus error frame" in w.message and w.state == "running" for w in notes), notes
    last = [m.message for m in ep.messages([DIAGNOSTICS])][-1].devices[0]
    extra = {kv.key: kv.value for kv in last.extra}
    assert extra["error_frames"] == "3" and extra["duplicate_pdos"] == "1"
    stored = json.loads(ep.summary["faults"])
    assert any("bus error frame" in w["message"] for w in stored)
