"""Episodes recorded from the simulated rig, read back from the MCAP file.

Every topic is there; every sample is the one its emulator sent (nothing lost, nothing
duplicated); log_time never decreases; capture times match the emulators' true times; a
device lost mid-episode leaves the others recording; SIGINT/SIGTERM finish the file and after
SIGKILL the repair recovers all but the last second, as does the next `uvta-capture` run.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

import uvta.capture.recorder as recorder_module
from uvta.archive.layout import find_unfinished
from uvta.archive.repair import repair_episode
from uvta.archive.topics import (
    CAMERA_IMAGE,
    DIAGNOSTICS,
    EXO,
    FSR,
    TF,
    tracker_pose_topic,
    tracker_raw_topic,
)
from uvta.archive.writer import is_finished
from uvta.capture.faults import SILENCE_NS
from uvta.capture.messages import MessageBuilder
from uvta.capture.recorder import Recorder
from uvta.capture.summary import EpisodeSummary
from uvta.drivers.base import Device, FsrReading, Health, Sample, SampleSink
from uvta.drivers.camera import jpeg_problem
from uvta.drivers.exo_codec import ExoCalibration
from uvta.drivers.tracker_replay import read_pose_file
from uvta.rig_calibration import RigCalibration
from uvta.sim.fsr_emulator import DELIVERED, UNPLUGGED, read_log
from uvta.sim.rig import SimOptions, open_sim
from uvta.sim.scene import WRIST_T_CAMERA, WRIST_T_TRACKER, Scene, SceneConfig

EPISODE_S = 3.0
# The board's 100 ppm skew only shows in arrival times once its sample phase has slipped by
# a whole 1 ms USB poll: 10 s after it powers up. Before that no estimator can see it (the
# first episode of a session would be up to 1 ms off), so the timed episode starts later.
CLOCK_LEARNED_AFTER_S = 12.0
SIGKILL_AFTER_S = 4.0
MS, S = 1_000_000, 1_000_000_000


# -- reading episodes -------------------------------------------------------------------------
@dataclass
class Episode:
    """One episode file as read back: messages in file order, per topic, and its metadata."""

    path: Path
    order: list[tuple[str, int, int]] = field(default_factory=list)  # topic, log, publish
    topics: dict[str, list[tuple[int, int, Any]]] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    def messages(self, topic: str) -> list[Any]:
        return [m for _, _, m in self.topics.get(topic, [])]


def read_episode(path: Path) -> Episode:
    """Everything in a finished episode file."""
    ep = Episode(path)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, ch, m, msg in reader.iter_decoded_messages(log_time_order=False):
            ep.order.append((ch.topic, m.log_time, m.publish_time))
            ep.topics.setdefault(ch.topic, []).append((m.log_time, m.publish_time, msg))
            ep.schemas[ch.topic] = schema.name
        ep.metadata = {r.name: dict(r.metadata) for r in reader.iter_metadata()}
    return ep


def stamp_ns(msg: Any) -> int:
    return msg.timestamp.seconds * S + msg.timestamp.nanos


def unwrap(values: np.ndarray, bits: int) -> np.ndarray:
    """A wrapping counter of an emulator log made monotonic (as the drivers do)."""
    v = values.astype(np.int64)
    return v + (np.concatenate([[0], np.cumsum(np.diff(v) < 0)]) << bits)


def fsr_seqs(ep: Episode) -> np.ndarray:
    return np.array([m.seq for m in ep.messages(FSR)], dtype=np.int64)


def in_window(log_seq: np.ndarray, got: np.ndarray) -> np.ndarray:
    return (log_seq >= got.min()) & (log_seq <= got.max())


def wait_for(cond, timeout_s: float = 20.0, every_s: float = 0.05) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(every_s)
    return cond()


# -- one simulated session, two episodes ------------------------------------------------------
class Tap(Device):
    """A driver as it is, noting the seq of every sample it hands to the recorder."""

    def __init__(self, inner: Device) -> None:
        super().__init__(inner.stream)
        self.inner = inner
        self.device_clock = inner.device_clock
        self.seqs: list[int] = []

    def _open(self, sink: SampleSink) -> list:
        def tap(sample: Sample) -> None:
            self.seqs.append(sample.seq)
            sink(sample)

        self.inner.start(tap)
        return []  # the inner driver runs its own loops

    def _close(self) -> None:
        self.inner.stop()

    def health(self) -> Health:
        return self.inner.health()


@dataclass
class Recorded:
    """An episode recorded in-process, with what the emulators sent meanwhile."""

    episode: Episode
    summary: EpisodeSummary
    epoch_offset_ns: int
    fsr_sent: np.ndarray = field(repr=False)
    exo_log: Any = field(repr=False)
    camera_log: list = field(repr=False)
    poses: Any = field(repr=False)
    exo_delivered: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    scene_t0_ns: int = 0
    unplug: tuple[int, int] | None = None  # FSR cable out, back in (monotonic ns)


@pytest.fixture(scope="module")
def sim_session(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Recorded]:
    """One simulated session: an episode with the FSR unplugged for 1 s, a clean one, and one
    whose FSR board stops streaming (port still open) 1.5 s before it ends."""
    out = tmp_path_factory.mktemp("sim")
    session = open_sim(SimOptions())
    sim = session.sim
    assert sim is not None
    exo = Tap(next(d for d in session.devices if d.stream == "exo"))
    session.devices = [exo if d.stream == "exo" else d for d in session.devices]
    rec = session.recorder(session.calibration)
    fsr = next(d for d in session.devices if d.stream == "fsr")
    paths, summaries, unplug = {}, {}, None
    try:
        rec.start()
        for name in ("faulty", "clean", "stalled"):
            paths[name] = out / f"{name}.mcap"
            if name == "clean":  # let the clock estimators learn the devices' clocks
                board_t0 = sim.fsr.events("ready")[0]["t0_ns"]
                left = board_t0 / S + CLOCK_LEARNED_AFTER_S - time.monotonic()
                time.sleep(max(0.0, left))
            meta = session.metadata(
                task="liquid_transfer", episode_id=name, operator="tester", glove="blue",
                started="2026-01-01T00:00:00+00:00", calibration=session.calibration,
            )  # fmt: skip
            rec.start_episode(paths[name], meta, session.attachments())
            if name == "faulty":
                time.sleep(1.0)
                start = sim.fsr.unplug(1.0)
                replug = sim.fsr.wait_event("replug", 10.0)
                assert replug is not None, "the FSR emulator never replugged"
                unplug = (start, replug["end_ns"])
                assert wait_for(lambda: fsr.health().reconnects == 1, 10.0)
                time.sleep(1.0)
            elif name == "stalled":
                time.sleep(0.5)
                sim.fsr.stream(False)
                time.sleep(1.5)
            else:
                time.sleep(EPISODE_S)
            summaries[name] = rec.stop_episode()
        rec.close()  # stops the devices: the tracker child closes its log
        sent, exo_log, frames = sim.fsr.sent(), sim.exo.log(), list(sim.camera.log)
        poses = read_pose_file(sim.tracker_log)
    finally:
        rec.close()
        session.close()
    common = dict(
        epoch_offset_ns=rec.epoch_offset_ns, fsr_sent=sent, exo_log=exo_log,
        camera_log=frames, poses=poses, scene_t0_ns=sim.scene_t0_ns,
        exo_delivered=np.array(exo.seqs, dtype=np.int64),
    )  # fmt: skip
    return {
        "clean": Recorded(read_episode(paths["clean"]), summaries["clean"], **common),
        "stalled": Recorded(read_episode(paths["stalled"]), summaries["stalled"], **common),
        "faulty": Recorded(
            read_episode(paths["faulty"]), summaries["faulty"], **common, unplug=unplug
        ),
    }


@pytest.fixture(scope="module")
def clean(sim_session: dict[str, Recorded]) -> Recorded:
    return sim_session["clean"]


@pytest.fixture(scope="module")
def faulty(sim_session: dict[str, Recorded]) -> Recorded:
    return sim_session["faulty"]


# -- what the file holds ----------------------------------------------------------------------
def test_every_topic_reads_back_with_its_schema(clean: Recorded) -> None:
    ep = clean.episode
    expected = {
        CAMERA_IMAGE: "foxglove.CompressedImage",
        FSR: "uvta.FsrSample",
        EXO: "uvta.ExoSample",
        tracker_pose_topic("reference"): "foxglove.PoseInFrame",
        tracker_pose_topic("wrist"): "foxglove.PoseInFrame",
        TF: "foxglove.FrameTransforms",
        DIAGNOSTICS: "uvta.Diagnostics",
    }
    for topic, schema in expected.items():
        assert ep.schemas.get(topic) == schema, topic
        assert len(ep.topics[topic]) > 0, topic
    assert len(ep.topics[DIAGNOSTICS]) >= EPISODE_S - 1  # about one a second
    images = ep.messages(CAMERA_IMAGE)
    assert {(m.frame_id, m.format) for m in images} == {("camera", "jpeg")}
    assert all(jpeg_problem(m.data) == "" for m in images)
    for m in images[:: max(1, len(images) // 10)]:
        img = cv2.imdecode(np.frombuffer(m.data, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape == (480, 640, 3)
    for tfs in ep.messages(TF):
        pairs = [(t.parent_frame_id, t.child_frame_id) for t in tfs.transforms]
        assert pairs == [("world", "wrist"), ("wrist", "camera")]
    names = {d.name for m in ep.messages(DIAGNOSTICS) for d in m.devices}
    assert names == {"fsr", "exo", "camera/wrist", "tracker"}


def test_retargeted_hand_is_written_as_derived_channels(clean: Recorded) -> None:
    ep = clean.episode
    assert ep.schemas.get("/hand/fingertips") == "foxglove.PosesInFrame"
    assert ep.schemas.get("/hand/sharpa/joints") == "uvta.SharpaJoints"
    joints = ep.messages("/hand/sharpa/joints")
    assert len(joints) >= 60 * (EPISODE_S - 1)  # at least 60 Hz
    exo_seqs = {m.seq for m in ep.messages(EXO)}
    assert all(m.source_seq in exo_seqs and len(m.positions) == 22 for m in joints)
    assert sum(m.success for m in joints) >= 0.95 * len(joints)


def test_session_calibration_and_summary_metadata(clean: Recorded) -> None:
    meta = clean.episode.metadata
    session = meta["uvta.session"]
    assert session["task"] == "liquid_transfer" and session["episode_id"] == "clean"
    assert session["operator"] == "tester" and session["glove"] == "blue"
    assert session["embodiment"] == "human"
    assert session["software_version"] and session["start_time"].startswith("2026-01-01")
    rig = json.loads(session["rig"])
    assert rig["simulated"] is True and rig["fsr_rate_hz"] == 1000
    cal = meta["uvta.calibration"]
    assert cal["status"] == "calibrated"
    doc = RigCalibration.from_dict(json.loads(cal["json"]))
    assert doc.calibration_id == cal["calibration_id"] == session["calibration_id"]
    np.testing.assert_allclose(doc.wrist_T_camera, WRIST_T_CAMERA)
    clock = meta["uvta.clock"]
    assert int(clock["epoch_offset_ns"]) == clean.epoch_offset_ns
    assert clock["device_clock.camera/wrist"] == "host"
    summary = meta["uvta.summary"]
    assert summary["degraded"] == str(clean.summary.degraded).lower()
    assert int(summary["samples.fsr"]) == len(clean.episode.topics[FSR])
    assert int(summary["samples.exo"]) == len(clean.episode.topics[EXO])
    assert int(summary["samples.camera/wrist"]) == len(clean.episode.topics[CAMERA_IMAGE])
    assert 0.9 * EPISODE_S < float(summary["duration_s"]) < 60


# -- nothing lost, nothing duplicated, values as sent -----------------------------------------
def test_fsr_frames_are_the_boards_frames_none_lost_or_doubled(clean: Recorded) -> None:
    sent, msgs = clean.fsr_sent, clean.episode.messages(FSR)
    got = fsr_seqs(clean.episode)
    assert (np.diff(got) > 0).all(), "FSR frames out of order or duplicated"
    log_seq = unwrap(sent["seq"], 16)
    window = in_window(log_seq, got)
    delivered = log_seq[window & (sent["code"] == DELIVERED)]
    np.testing.assert_array_equal(got, delivered)  # every frame the board got out, once
    row = {int(s): i for i, s in enumerate(log_seq)}
    idx = np.array([row[int(s)] for s in got])
    counts = np.array([list(m.counts) for m in msgs])
    np.testing.assert_array_equal(counts, sent["counts"][idx])
    dev_ns = np.array([m.device_time_ns for m in msgs])
    np.testing.assert_array_equal(dev_ns, unwrap(sent["t_dev_us"][idx], 32) * 1000)
    # frames the board could not get out (a full FIFO under load) are reported as drops (the
    # count may also hold a gap just before the first frame of the episode)
    assert clean.summary.drops["fsr"] >= int(window.sum()) - len(got)


def test_exo_counts_are_what_the_nodes_sent(clean: Recorded) -> None:
    log, msgs = clean.exo_log, clean.episode.messages(EXO)
    got = np.array([m.seq for m in msgs], dtype=np.int64)
    assert (np.diff(got) > 0).all(), "exo samples out of order or duplicated"
    # every sample the driver handed over is in the file, once
    delivered = clean.exo_delivered
    np.testing.assert_array_equal(got, delivered[in_window(delivered, got)])
    # ... and is a SYNC period every node answered, with the counts they sent
    row = {int(s): i for i, s in enumerate(log.index)}
    idx = np.array([row[int(s)] for s in got])
    assert log.complete()[idx].all()
    counts = np.array([list(m.counts) for m in msgs])
    np.testing.assert_array_equal(counts, log.counts[idx])
    assert [m.sync_counter for m in msgs] == log.counter[idx].tolist()
    angles = np.array([list(m.angles) for m in msgs])
    np.testing.assert_allclose(angles, ExoCalibration().angles(counts), atol=1e-12)
    # the angles are the hand's joints when the nodes latched (+-1 count of noise)
    scene = Scene(SceneConfig(seed=0))
    truth = np.array([scene.joints(t) for t in log.t[idx]])
    off = np.angle(np.exp(1j * (angles - truth)))
    assert np.abs(off).max() < 2.5 * 2 * np.pi / 16384
    # answered periods the driver gave up on (its PDO timeout, when starved of CPU) are drops
    answered = log.index[in_window(log.index, got) & log.complete()]
    lost = np.setdiff1d(answered, got)
    assert clean.summary.drops["exo"] >= len(lost)


def test_camera_jpegs_are_the_bytes_the_camera_sent(clean: Recorded) -> None:
    rows = clean.episode.topics[CAMERA_IMAGE]
    capture = np.array([p for _, p, _ in rows]) - clean.epoch_offset_ns
    assert (np.diff(capture) > 0).all(), "camera frames out of order or duplicated"
    frames = [f for f in clean.camera_log if capture[0] <= f.capture_ns <= capture[-1]]
    sent = [f for f in frames if f.delivered]
    # the buffer timestamp is the capture time: each file frame is one logged frame, exactly
    assert capture.tolist() == [f.capture_ns for f in sent]
    assert [hashlib.sha1(m.data).hexdigest() for _, _, m in rows] == [f.sha1 for f in sent]
    assert clean.summary.drops["camera/wrist"] >= len(frames) - len(sent)


def test_tracker_poses_are_what_the_child_sent(clean: Recorded) -> None:
    poses = clean.poses
    for role in ("reference", "wrist"):
        raw = clean.episode.messages(tracker_raw_topic(role))
        pose = clean.episode.messages(tracker_pose_topic(role))
        serial = raw[0].serial
        mine = np.array([s == serial for s in poses.serial])
        t_log = poses.t_ns[mine]
        dev = np.array([m.device_time_ns for m in raw])
        assert (np.diff(dev) > 0).all(), f"{role} poses out of order or duplicated"
        window = (t_log >= dev[0]) & (t_log <= dev[-1])
        np.testing.assert_array_equal(dev, t_log[window])  # the child's clock, every pose
        assert all(m.tracking for m in raw) and len(pose) == len(raw)
        p = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in pose])
        q = np.array([[o.x, o.y, o.z, o.w] for o in (m.pose.orientation for m in pose)])
        np.testing.assert_array_equal(p, poses.position[mine][window])
        np.testing.assert_array_equal(q, poses.quaternion[mine][window])
    assert clean.summary.drops["tracker"] == 0


# -- time -------------------------------------------------------------------------------------
def fsr_times(r: Recorded) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(true, estimated, arrival) host monotonic ns of every FSR frame in the episode."""
    rows = r.episode.topics[FSR]
    row = {int(s): i for i, s in enumerate(unwrap(r.fsr_sent["seq"], 16))}
    true = r.fsr_sent["true_ns"][[row[m.seq] for _, _, m in rows]]
    estimate = np.array([pub for _, pub, _ in rows]) - r.epoch_offset_ns
    arrival = np.array([log for log, _, _ in rows]) - r.epoch_offset_ns
    return true, estimate, arrival


def test_log_time_never_decreases_and_publish_time_is_the_payload_time(clean: Recorded) -> None:
    logs = np.array([log for _, log, _ in clean.episode.order])
    assert (np.diff(logs) >= 0).all()
    for topic, rows in clean.episode.topics.items():
        for _, pub, msg in rows:
            if topic == TF:
                assert {stamp_ns(t) for t in msg.transforms} == {pub}, topic
            else:
                assert stamp_ns(msg) == pub, topic
    # log_time is the host arrival: never before the true capture time, rarely long after
    true, _, arrival = fsr_times(clean)
    assert (arrival > true).all()
    assert np.median(arrival - true) < 50 * MS


def test_fsr_capture_times_are_within_half_a_millisecond(clean: Recorded) -> None:
    true, estimate, arrival = fsr_times(clean)
    err_us, arr_us = np.abs(estimate - true) / 1e3, np.abs(arrival - true) / 1e3
    p50, p99, arr99 = (
        np.percentile(err_us, 50),
        np.percentile(err_us, 99),
        np.percentile(arr_us, 99),
    )
    numbers = f"estimate p50 {p50:.0f} us p99 {p99:.0f} us; arrival p99 {arr99:.0f} us"
    assert p99 < 500, numbers
    assert p99 < arr99, numbers


def transform_matrix(tf: Any) -> np.ndarray:
    m = np.eye(4)
    r, t = tf.rotation, tf.translation
    m[:3, :3] = Rotation.from_quat([r.x, r.y, r.z, r.w]).as_matrix()
    m[:3, 3] = [t.x, t.y, t.z]
    return m


def pose_matrix(pose: Any) -> np.ndarray:
    m = np.eye(4)
    o, p = pose.orientation, pose.position
    m[:3, :3] = Rotation.from_quat([o.x, o.y, o.z, o.w]).as_matrix()
    m[:3, 3] = [p.x, p.y, p.z]
    return m


def test_tf_chains_the_tracker_poses_through_the_calibration(clean: Recorded) -> None:
    # world -> wrist = reference^-1 * wrist tracker * (wrist_T_tracker)^-1, from the poses just
    # before it in the file, with the scene's true mounting; wrist -> camera is the mounting
    ep, reference, checked = clean.episode, None, 0
    rows = {t: iter(ep.messages(t)) for t in (TF, *map(tracker_pose_topic, ("reference", "wrist")))}
    wrist_tracker = None
    for topic, _, _ in ep.order:
        if topic not in rows:
            continue
        msg = next(rows[topic])
        if topic == tracker_pose_topic("reference"):
            reference = pose_matrix(msg.pose)
        elif topic == tracker_pose_topic("wrist"):
            wrist_tracker = pose_matrix(msg.pose)
        elif reference is not None and wrist_tracker is not None:
            world_wrist, wrist_camera = (transform_matrix(tf) for tf in msg.transforms)
            expected = np.linalg.solve(reference, wrist_tracker) @ np.linalg.inv(WRIST_T_TRACKER)
            np.testing.assert_allclose(world_wrist, expected, atol=1e-9)
            np.testing.assert_allclose(wrist_camera, WRIST_T_CAMERA, atol=1e-9)
            checked += 1
    assert checked >= len(ep.topics[TF]) - 1


def test_tf_follows_the_scenes_wrist(clean: Recorded) -> None:
    # Each world -> wrist lies on the scene's true wrist path, within tracker noise, at a time
    # close to its estimated capture time (the child's ticks sit on the scene's 4 ms grid).
    period = S / SimOptions().tracker_rate_hz
    scene = Scene(SceneConfig(seed=0))
    rows = clean.episode.topics[TF]
    when = np.array([pub for _, pub, _ in rows]) - clean.epoch_offset_ns - clean.scene_t0_ns
    ticks = np.arange(round(when[0] / period) - 50, round(when[-1] / period) + 51)
    path = np.array([scene.wrist_pose(k * period / S)[:3, 3] for k in ticks])
    errors = []
    for (_, _, msg), t in list(zip(rows, when, strict=True))[::10]:
        near = np.abs(ticks * period - t) <= 50 * period  # +-200 ms of the estimate
        position = transform_matrix(msg.transforms[0])[:3, 3]
        errors.append(np.linalg.norm(path[near] - position, axis=1).min())
    assert np.percentile(errors, 99) < 1e-3, np.percentile(errors, 99)


# -- a device lost mid-episode ----------------------------------------------------------------
def test_unplugged_fsr_leaves_the_others_recording_and_marks_the_episode(faulty: Recorded) -> None:
    ep, summary = faulty.episode, faulty.summary
    assert faulty.unplug is not None
    out_ns, back_ns = faulty.unplug
    # the FSR lost what the cable did not carry, and that is reported
    sent, got = faulty.fsr_sent, fsr_seqs(ep)
    log_seq = unwrap(sent["seq"], 16)
    window = in_window(log_seq, got)
    missing = np.setdiff1d(log_seq[window], got)
    unplugged = log_seq[window & (sent["code"] == UNPLUGGED)]
    assert len(unplugged) > 900 and np.isin(unplugged, missing).all()
    assert summary.drops["fsr"] >= len(missing)
    # anything else missing went with the old port's buffer or before the port reopened
    true = dict(zip(log_seq.tolist(), sent["true_ns"].tolist(), strict=True))
    others = np.setdiff1d(missing, unplugged)
    assert all(out_ns - 200 * MS < true[s] < back_ns + 2 * S for s in others)
    assert summary.degraded and ep.metadata["uvta.summary"]["degraded"] == "true"
    assert any("fsr" in p and "reconnected" in p for p in summary.problems)
    assert any("fsr" in p and "lost" in p for p in summary.problems)
    fsr_diag = [d for m in ep.messages(DIAGNOSTICS) for d in m.devices if d.name == "fsr"]
    assert fsr_diag[-1].reconnects == fsr_diag[0].reconnects + 1
    assert fsr_diag[-1].dropped - fsr_diag[0].dropped >= len(unplugged)
    # the other devices recorded straight through the outage
    for topic in (EXO, CAMERA_IMAGE, tracker_pose_topic("wrist")):
        capture = np.array([p for _, p, _ in ep.topics[topic]]) - faulty.epoch_offset_ns
        assert capture[0] < out_ns - 500 * MS and capture[-1] > back_ns + 500 * MS, topic
        during = capture[(capture > out_ns - 100 * MS) & (capture < back_ns + 100 * MS)]
        assert np.diff(during).max() < 200 * MS, topic
    exo = np.array([m.seq for m in ep.messages(EXO)])
    delivered = faulty.exo_delivered
    np.testing.assert_array_equal(exo, delivered[in_window(delivered, exo)])


def test_a_stream_silent_to_the_episode_end_is_a_fault_window(
    sim_session: dict[str, Recorded],
) -> None:
    # no later sample shows the gap: the recorder sees the silence itself
    stalled = sim_session["stalled"]
    ep, summary = stalled.episode, stalled.summary
    last = max(p for _, p, _ in ep.topics[FSR])
    end = max(p for _, p, _ in ep.topics[EXO])
    assert (end - last) / S > 1.0  # the board stopped ~1.5 s before the end
    windows = [w for w in summary.faults if w.stream == "fsr" and w.kind == "samples"]
    assert len(windows) == 1, summary.faults
    w = windows[0]
    assert abs(w.start_ns - last) < 1 * MS and w.end_ns >= end - 300 * MS, (w, last, end)
    assert summary.degraded
    assert any(p.startswith("fsr: no samples in 1.") for p in summary.problems), summary.problems
    written = [f for m in ep.messages(DIAGNOSTICS) for f in m.faults if f.stream == "fsr"]
    assert written and written[-1].open is False  # /diagnostics carries it too, closed


def test_every_silence_window_holds_a_silence_of_the_file(
    sim_session: dict[str, Recorded],
) -> None:
    # a window with no sample lost is only a silence: the stream's samples in the file must
    # leave a hole of at least the silence threshold inside it (none made up by a busy writer)
    topic = {"fsr": FSR, "exo": EXO, "camera/wrist": CAMERA_IMAGE,
             **{f"tracker/{r}": tracker_pose_topic(r) for r in ("reference", "wrist")}}  # fmt: skip
    checked = 0
    for name, rec in sim_session.items():
        for w in rec.summary.faults:
            if w.kind != "samples" or w.lost:
                continue
            t = np.array([p for _, p, _ in rec.episode.topics.get(topic[w.stream], [])])
            edges = np.unique(np.r_[w.start_ns, t[(t > w.start_ns) & (t < w.end_ns)], w.end_ns])
            assert np.diff(edges).max() >= 0.9 * SILENCE_NS, (name, w)
            checked += 1
    assert checked >= 1  # the stalled episode's at least


class Paced(Device):
    """A 1 kHz board whose frames reach the sink as they are due, except that from `hold_at`
    frames on it holds `hold` of them back and hands them over at once (a child process that
    was descheduled): device times stay contiguous, arrivals pause."""

    def __init__(self, stream: str, n: int, hold_at: int = -1, hold: int = 0) -> None:
        super().__init__(stream)
        self.n, self.hold_at, self.hold = n, hold_at, hold
        self.done = threading.Event()

    def _open(self, sink: SampleSink) -> list:
        def run() -> None:
            t0, counts = time.monotonic_ns(), np.zeros(20, np.uint16)
            for k in range(self.n):
                due = (
                    k
                    if not self.hold_at <= k < self.hold_at + self.hold
                    else self.hold_at + self.hold
                )
                time.sleep(max(0.0, (t0 + due * MS - time.monotonic_ns()) / S))
                sink(Sample(self.stream, k, k * MS, time.monotonic_ns(), FsrReading(counts)))
            self.done.set()

        return [(self.stream, run)]


def test_a_late_burst_that_fills_its_pause_is_no_fault(tmp_path: Path) -> None:
    # 0.5 s of a stream arrives at once, every frame there: nothing was lost, so no window
    steady, late = Paced("fsr", 2500), Paced("tactile", 2500, hold_at=800, hold=500)
    rec = Recorder([steady, late], MessageBuilder(np.eye(4), np.eye(4)))
    rec.start_episode(tmp_path / "late.mcap", {"uvta.session": {"task": "late"}})
    rec.start()
    try:
        assert steady.done.wait(30.0) and late.done.wait(30.0)
        rec.drain()
        summary = rec.stop_episode()
    finally:
        rec.close()
    assert summary.streams["tactile"].samples == 2500
    lost = [w for w in summary.faults if w.kind == "samples"]  # (the boards end as "stopped")
    assert not lost, lost


# -- a writer that fell behind ----------------------------------------------------------------
class Backlog(Device):
    """A board whose last `n` frames (1 kHz, arrived in the past) reach the sink all at once
    on `flood()`, as after the recorder's process was starved of CPU."""

    def __init__(self, n: int) -> None:
        super().__init__("fsr")
        self.n = n
        self.sink: SampleSink | None = None
        self.done = threading.Event()

    def _open(self, sink: SampleSink) -> list:
        self.sink = sink
        return []

    def flood(self) -> None:
        def run() -> None:
            t0, counts = time.monotonic_ns() - self.n * MS, np.zeros(20, np.uint16)
            for k in range(self.n):
                self.sink(Sample("fsr", k, k * MS, t0 + k * MS, FsrReading(counts)))  # type: ignore[misc]
            self.done.set()

        threading.Thread(target=run, daemon=True).start()


def record_backlog(path: Path, n: int, wait_s: float) -> tuple[EpisodeSummary, int, float]:
    """An episode over a backlog of `n` frames; (summary, epoch offset, seconds to stop)."""
    board = Backlog(n)
    rec = Recorder([board], MessageBuilder(np.eye(4), np.eye(4)))
    rec.start()
    try:
        rec.start_episode(path, {"uvta.session": {"task": "backlog"}})
        board.flood()
        assert board.done.wait(30.0)
        t = time.monotonic()
        summary = rec.stop_episode(wait_s=wait_s)
        return summary, rec.epoch_offset_ns, time.monotonic() - t
    finally:
        rec.close()


def test_a_writer_behind_logs_diagnostics_at_the_arrival_it_reached(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Diagnostics every 20 ms instead of every second, so that some are written while the
    # writer works through the backlog however fast this machine writes it.
    monkeypatch.setattr(recorder_module, "_DIAG_INTERVAL_NS", 20 * MS)
    summary, offset, _ = record_backlog(tmp_path / "ep.mcap", 60_000, wait_s=60.0)
    ep = read_episode(tmp_path / "ep.mcap")
    rows = ep.topics[FSR]
    assert len(rows) == summary.streams["fsr"].samples == 60_000
    # diagnostics written while the writer was behind did not push the frames' log_time on
    diag = ep.topics[DIAGNOSTICS]
    assert max(pub - log for log, pub, _ in diag) > 100 * MS, "the writer never fell behind"
    arrival = np.array([log for log, _, _ in rows]) - offset
    np.testing.assert_array_equal(arrival - arrival[0], np.arange(60_000) * MS)
    assert (np.diff([log for _, log, _ in ep.order]) >= 0).all()


def test_stopping_does_not_wait_forever_for_a_writer_behind(tmp_path: Path) -> None:
    summary, _, took_s = record_backlog(tmp_path / "ep.mcap", 100_000, wait_s=0.5)
    assert took_s < 10.0
    assert summary.degraded and any("fell behind" in p for p in summary.problems)
    assert is_finished(tmp_path / "ep.mcap")
    ep = read_episode(tmp_path / "ep.mcap")
    got = fsr_seqs(ep)
    assert 0 < len(got) < 100_000
    np.testing.assert_array_equal(got, np.arange(len(got)))  # a prefix, in order
    assert ep.metadata["uvta.summary"]["degraded"] == "true"


# -- crash and signals ------------------------------------------------------------------------
@dataclass
class Run:
    """A `uvta-capture` process and what it printed."""

    proc: subprocess.Popen
    out: Path
    stderr: list[str] = field(default_factory=list)
    recording: threading.Event = field(default_factory=threading.Event)
    recording_ns: int = 0  # when it said it started recording (monotonic)

    def text(self) -> str:
        return "".join(self.stderr)

    def wait(self) -> None:
        """Until it records; ends the run and fails the test if it never does."""
        if not self.recording.wait(90.0):
            end_group(self.proc)
            pytest.fail(f"uvta-capture did not start recording:\n{self.text()}")

    def wait_exit(self, timeout_s: float = 60.0) -> None:
        """Until it exits; a run that hangs is made to print its threads, then failed."""
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGABRT)  # faulthandler: every thread's traceback
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(5.0)
            time.sleep(0.5)
            pytest.fail(f"uvta-capture did not exit within {timeout_s:.0f} s:\n{self.text()}")

    def episode(self) -> Path:
        paths = [p for p in (self.out / "liquid_transfer").rglob("*.mcap") if p.stem != "killed"]
        assert len(paths) == 1, paths
        return paths[0]


def launch(out: Path, tmp: Path) -> Run:
    """Start `uvta-capture --sim` recording one 30 s episode (`Run.wait` for it to record)."""
    tmp.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "uvta.capture.cli", "--task", "liquid_transfer", "--sim"]
    cmd += ["--episodes", "1", "--duration", "30", "--warmup", "0.5", "--out", str(out)]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # the emulators' logs land in tmp; a hung run can be made to show its threads
        env={**os.environ, "TMPDIR": str(tmp), "PYTHONFAULTHANDLER": "1"},
        start_new_session=True,  # its own process group: the emulators can be cleaned up
    )
    run = Run(proc, out)

    def read() -> None:
        for line in proc.stderr:  # type: ignore[union-attr]
            run.stderr.append(line)
            if line.startswith("recording "):
                run.recording_ns = time.monotonic_ns()
                run.recording.set()

    threading.Thread(target=read, daemon=True).start()
    return run


def end_group(proc: subprocess.Popen) -> None:
    """Kill what is left of a run's process group (its emulators, after a SIGKILL)."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(5.0)


@dataclass
class Killed:
    """An episode whose recorder was SIGKILLed, and what its FSR board had sent."""

    path: Path
    kill_ns: int
    recording_ns: int
    fsr_sent: np.ndarray


@pytest.fixture(scope="module")
def killed(tmp_path_factory: pytest.TempPathFactory) -> Killed:
    base = tmp_path_factory.mktemp("killed")
    run = launch(base / "archive", base / "tmp")
    run.wait()
    try:
        time.sleep(SIGKILL_AFTER_S)
        kill_ns = time.monotonic_ns()
        os.kill(run.proc.pid, signal.SIGKILL)
        run.proc.wait(10.0)
        # orphaned emulators notice within 0.5 s and close their logs; then clean up the rest
        time.sleep(1.5)
    finally:
        end_group(run.proc)
    logs = list((base / "tmp").glob("uvta-sim-*/fsr/sent.bin"))
    assert len(logs) == 1, logs
    return Killed(run.episode(), kill_ns, run.recording_ns, read_log(logs[0]))


def test_sigkill_leaves_an_unfinished_file_that_repair_recovers(
    killed: Killed, tmp_path: Path
) -> None:
    assert not is_finished(killed.path)
    assert list(find_unfinished(killed.path.parents[2])) == [killed.path]
    path = tmp_path / "killed.mcap"
    shutil.copy(killed.path, path)
    report = repair_episode(path)
    assert is_finished(path) and (tmp_path / "killed.mcap.unfinished").exists()
    ep = read_episode(path)
    assert report.messages == len(ep.order)
    assert {"uvta.session", "uvta.calibration", "uvta.repair"} <= set(ep.metadata)
    assert "uvta.summary" not in ep.metadata
    # the recovered FSR frames are every frame the board got out, from the episode's start
    got = fsr_seqs(ep)
    sent = killed.fsr_sent
    log_seq = unwrap(sent["seq"], 16)
    delivered = log_seq[in_window(log_seq, got) & (sent["code"] == DELIVERED)]
    np.testing.assert_array_equal(got, delivered)
    true = dict(zip(log_seq.tolist(), sent["true_ns"].tolist(), strict=True))
    assert true[int(got[0])] < killed.recording_ns + 200 * MS
    # ... up to the last second before the kill (the unflushed chunk), with 0.5 s of slack for
    # the writer's backlog on a loaded machine
    lost_s = (killed.kill_ns - true[int(got[-1])]) / S
    # how far behind the writer was: its last diagnostics' write time against the arrival
    # time it had reached (a starved machine shows here, not in the flush)
    _, log, pub = max(r for r in ep.order if r[0] == DIAGNOSTICS)
    lag = f"writer {(pub - log) / S:.2f} s behind at its last diagnostics"
    assert 0 < lost_s < 1.5, f"lost the last {lost_s:.2f} s ({lag})"
    for topic in (EXO, CAMERA_IMAGE, TF, DIAGNOSTICS):
        assert len(ep.topics.get(topic, [])) > 0, topic


@pytest.fixture(scope="module")
def interrupted_runs(
    killed: Killed, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, tuple[Run, Path]]:
    """Two runs stopped mid-episode by SIGINT and SIGTERM; each archive held a copy of the
    killed episode when the run started. One after the other: two simulated rigs at once
    overload two cores (their emulators fall behind real time and a 1.5 s episode can miss
    a whole stream), which is not what these tests are about."""
    runs = {}
    for name in ("SIGINT", "SIGTERM"):
        base = tmp_path_factory.mktemp(name.lower())
        left = base / "archive" / "liquid_transfer" / killed.path.parent.name / "killed.mcap"
        left.parent.mkdir(parents=True)
        shutil.copy(killed.path, left)
        run = launch(base / "archive", base / "tmp")
        runs[name] = (run, left)
        try:
            run.wait()
            time.sleep(1.5)
            run.proc.send_signal(signal.Signals[name])
            run.wait_exit()
        finally:
            end_group(run.proc)
    return runs


@pytest.fixture(params=["SIGINT", "SIGTERM"])
def interrupted(
    request: pytest.FixtureRequest, interrupted_runs: dict[str, tuple[Run, Path]]
) -> tuple[Run, Path]:
    return interrupted_runs[request.param]


def test_a_signal_mid_episode_finishes_the_file(interrupted: tuple[Run, Path]) -> None:
    run, _ = interrupted
    assert run.proc.returncode == 0, run.text()
    path = run.episode()
    assert is_finished(path)
    ep = read_episode(path)
    summary = ep.metadata["uvta.summary"]
    assert {"uvta.session", "uvta.calibration", "uvta.summary"} <= set(ep.metadata)
    with open(path, "rb") as f:
        stats = make_reader(f).get_summary().statistics  # type: ignore[union-attr]
    assert stats.message_count == len(ep.order)
    got = fsr_seqs(ep)
    span = f"{got[0]}..{got[-1]}" if len(got) else "none"
    said = f"summary {summary}; fsr seqs {span}, {len(got)} in the file\n{run.text()}"
    assert int(summary.get("samples.fsr", 0)) == len(got) > 500, said
    assert int(summary["drops.fsr"]) >= got[-1] - got[0] + 1 - len(got), said
    assert 1.0 < float(summary["duration_s"]) < 30.0, said  # stopped by the signal, not the clock
    stdout = run.proc.stdout.read()  # type: ignore[union-attr]
    assert str(path) in stdout  # the episode's summary table


def test_the_next_run_repairs_an_unfinished_episode_and_says_so(
    interrupted: tuple[Run, Path], killed: Killed
) -> None:
    run, left = interrupted
    said = [line for line in run.stderr if line.startswith("repaired unfinished episode")]
    assert len(said) == 1 and str(left) in said[0], run.text()
    kept = int(re.search(r"\((\d+) messages kept", said[0]).group(1))  # type: ignore[union-attr]
    assert is_finished(left) and left.with_name(left.name + ".unfinished").exists()
    ep = read_episode(left)
    assert kept == len(ep.order) > 0 and len(fsr_seqs(ep)) > 0
