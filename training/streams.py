"""One episode's streams as time-stamped arrays, for either embodiment.

Read through `uvta.archive.reader` (the one archive reader). Times are the estimated capture
times (publish time, epoch ns). Human episodes give the wrist from `/tf` (world -> wrist),
the hand from the retargeted `/hand/sharpa/joints` and touch from the raw `/tactile/fsr`
counts; robot episodes give the measured and commanded wrist and hand, and touch from VTPM
of the five Wave deformation maps (training/vtpm.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uvta.archive.reader import SCENE, ArchiveError, Episode, open_episode
from uvta.archive.topics import (
    CAMERA_IMAGE,
    EXO,
    FSR,
    ROBOT_EE_COMMAND,
    ROBOT_EE_POSE,
    ROBOT_HAND_COMMAND,
    ROBOT_HAND_STATE,
    SHARPA_JOINTS,
    TF,
    WORLD,
    WRIST,
    robot_deformation_topic,
)
from uvta.hand import FINGERS
from uvta.ik.exo_retarget import ExoRetargeter
from uvta.training.vtpm import Vtpm

HUMAN, ROBOT = "human", "robot"


class EpisodeRejected(Exception):
    """An episode that cannot become training data; the message says why."""


@dataclass
class Stream:
    """Samples of one signal: times (N,) int64 epoch ns, sorted, and values (N, ...)."""

    times_ns: np.ndarray
    values: np.ndarray


@dataclass
class EpisodeStreams:
    """Everything training takes from one episode."""

    path: Path
    embodiment: str  # "human" or "robot"
    task: str
    episode_id: str
    images: list[bytes]  # JPEG bytes, one per image time
    image_times_ns: np.ndarray
    tactile: Stream  # (N, 20): FSR counts (human) or VTPM taxels (robot)
    wrist: Stream  # (N, 4, 4) measured wrist pose in world
    joints: Stream  # (N, 22) measured Sharpa joints (human: retargeted)
    wrist_command: Stream | None = None  # robot only: commanded wrist (N, 4, 4)
    joints_command: Stream | None = None  # robot only: commanded joints (N, 22)
    #: The `uvta.scene` record of a simulated episode (cup and bowl on the table, fill):
    #: empty for real recordings. Only the ladder's privileged-state rung reads it.
    scene: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)  # what was skipped while reading


def _matrix(rotation: object, translation: object) -> np.ndarray:
    """4x4 from protobuf x, y, z, w quaternion and x, y, z vector messages."""
    from scipy.spatial.transform import Rotation

    r, t = rotation, translation
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat([r.x, r.y, r.z, r.w]).as_matrix()  # type: ignore[attr-defined]
    m[:3, 3] = [t.x, t.y, t.z]  # type: ignore[attr-defined]
    return m


def _stream(times: list[int], values: list[np.ndarray], what: str, ep: Episode) -> Stream:
    if len(times) < 2:
        raise EpisodeRejected(f"{ep.path}: {what} has {len(times)} samples; need at least 2")
    t = np.asarray(times, np.int64)
    order = np.argsort(t, kind="stable")
    return Stream(t[order], np.asarray(values)[order])


def _require(ep: Episode, topics: list[str]) -> None:
    have = ep.topics()
    missing = [t for t in topics if have.get(t) is None or have[t].count == 0]
    if missing:
        raise EpisodeRejected(f"{ep.path}: no messages on {', '.join(missing)}")


def read_streams(path: Path | str, vtpm: Vtpm | None = None) -> EpisodeStreams:
    """Read one episode; raises ArchiveError (unreadable) or EpisodeRejected (unusable)."""
    ep = open_episode(path)
    embodiment = ep.session.get("embodiment", HUMAN)
    if embodiment == HUMAN:
        return _read_human(ep)
    if embodiment == ROBOT:
        return _read_robot(ep, vtpm or Vtpm.default())
    raise EpisodeRejected(f"{ep.path}: embodiment {embodiment!r}; expected human or robot")


def _images(msg: object, out: tuple[list[int], list[bytes]]) -> None:
    out[0].append(msg.publish_time_ns)  # type: ignore[attr-defined]
    out[1].append(bytes(msg.message.data))  # type: ignore[attr-defined]


def _image_stream(ep: Episode, img: tuple[list[int], list[bytes]]) -> tuple[np.ndarray, list]:
    """Image capture times (sorted) and their JPEGs in the same order."""
    if len(img[0]) < 2:
        raise EpisodeRejected(f"{ep.path}: {CAMERA_IMAGE} has {len(img[0])} images; need 2")
    t = np.asarray(img[0], np.int64)
    order = np.argsort(t, kind="stable")
    return t[order], [img[1][i] for i in order]


def _largest_gap_s(times: list[int], span: tuple[int, int]) -> float:
    """The longest stretch of `span` (ns) without a sample, in seconds."""
    t = np.asarray([span[0], *sorted(times), span[1]], np.int64)
    return float(np.diff(t).max()) / 1e9


def _retarget(exo_t: list[int], exo_angles: list[np.ndarray], rate_hz: float) -> Stream:
    """Sharpa joints from the raw exoskeleton angles (exo FK + IK), at about `rate_hz`."""
    from uvta.ik import SharpaIK, load_exo

    solve = ExoRetargeter(load_exo(), SharpaIK())
    t = np.asarray(exo_t, np.int64)
    order = np.argsort(t, kind="stable")
    keep, last = [], None
    for i in order:  # thin the 500 Hz encoder stream to the rate the frames need
        if last is None or t[i] - last >= 1e9 / rate_hz:
            keep.append(i)
            last = t[i]
    q = [solve(exo_angles[i], int(t[i])).q for i in keep]
    return Stream(t[keep], np.asarray(q))


def _read_human(ep: Episode, max_gap_s: float = 0.1) -> EpisodeStreams:
    _require(ep, [CAMERA_IMAGE, FSR, TF])
    img: tuple[list[int], list[bytes]] = ([], [])
    fsr_t, fsr_v, tf_t, tf_v, q_t, q_v, exo_t, exo_v = [], [], [], [], [], [], [], []
    for m in ep.messages([CAMERA_IMAGE, FSR, TF, SHARPA_JOINTS, EXO]):
        if m.topic == CAMERA_IMAGE:
            _images(m, img)
        elif m.topic == FSR:
            fsr_t.append(m.publish_time_ns)
            fsr_v.append(np.asarray(m.message.counts, np.float32))
        elif m.topic == SHARPA_JOINTS:
            q_t.append(m.publish_time_ns)
            q_v.append(np.asarray(m.message.positions, np.float64))
        elif m.topic == EXO:
            exo_t.append(m.publish_time_ns)
            exo_v.append(np.asarray(m.message.angles, np.float64))
        else:
            for tf in m.message.transforms:
                if tf.parent_frame_id == WORLD and tf.child_frame_id == WRIST:
                    tf_t.append(m.publish_time_ns)
                    tf_v.append(_matrix(tf.rotation, tf.translation))
    if any(len(v) != 20 for v in fsr_v[:1]):
        raise EpisodeRejected(f"{ep.path}: {FSR} carries {len(fsr_v[0])} counts, expected 20")
    image_times, images = _image_stream(ep, img)
    notes = []
    # The online retargeting skips exo samples when the recorder's machine is busy; the raw
    # encoders are complete, so where the derived joints have holes they are recomputed.
    span = (int(image_times[0]), int(image_times[-1]))
    gap = _largest_gap_s(q_t, span) if q_t else float("inf")
    if gap > max_gap_s:
        if not exo_t:
            raise EpisodeRejected(f"{ep.path}: no messages on {SHARPA_JOINTS} or {EXO}")
        joints = _retarget(exo_t, exo_v, 100.0)
        notes.append(f"{SHARPA_JOINTS} has gaps up to {gap:.2f} s: retargeted {EXO} instead")
    else:
        joints = _stream(q_t, q_v, SHARPA_JOINTS, ep)
    return EpisodeStreams(
        path=ep.path,
        embodiment=HUMAN,
        task=ep.session.get("task", ""),
        episode_id=ep.session.get("episode_id", ep.path.stem),
        images=images,
        image_times_ns=image_times,
        tactile=_stream(fsr_t, fsr_v, FSR, ep),
        wrist=_stream(tf_t, tf_v, f"{TF} world->wrist", ep),
        joints=joints,
        notes=notes,
    )


def _read_robot(ep: Episode, vtpm: Vtpm) -> EpisodeStreams:
    tactile_topics = [robot_deformation_topic(f) for f in FINGERS]
    topics = [CAMERA_IMAGE, ROBOT_EE_POSE, ROBOT_EE_COMMAND, ROBOT_HAND_STATE, ROBOT_HAND_COMMAND]
    _require(ep, topics + tactile_topics)
    img: tuple[list[int], list[bytes]] = ([], [])
    poses: dict[str, tuple[list[int], list[np.ndarray]]] = {t: ([], []) for t in topics[1:]}
    maps: dict[int, dict[str, object]] = {}  # capture ns -> finger -> RawImage
    finger_of = dict(zip(tactile_topics, FINGERS, strict=True))
    for m in ep.messages(topics + tactile_topics):
        if m.topic == CAMERA_IMAGE:
            _images(m, img)
        elif m.topic in finger_of:
            maps.setdefault(m.publish_time_ns, {})[finger_of[m.topic]] = m.message
        elif m.topic in (ROBOT_EE_POSE, ROBOT_EE_COMMAND):
            poses[m.topic][0].append(m.publish_time_ns)
            poses[m.topic][1].append(_matrix(m.message.pose.orientation, m.message.pose.position))
        else:
            poses[m.topic][0].append(m.publish_time_ns)
            poses[m.topic][1].append(np.asarray(m.message.positions, np.float64))
    # A tactile sample is the five maps of one instant; an instant missing a finger is
    # dropped (and reported in the notes) rather than filled in.
    complete = sorted(t for t, f in maps.items() if len(f) == len(FINGERS))
    taxels = [vtpm.taxels(maps[t]) for t in complete]
    s = {t: _stream(*poses[t], t, ep) for t in topics[1:]}
    image_times, images = _image_stream(ep, img)
    notes = []
    if len(complete) < len(maps):
        notes.append(f"{len(maps) - len(complete)} tactile instants lack a finger's map: skipped")
    return EpisodeStreams(
        path=ep.path,
        embodiment=ROBOT,
        task=ep.session.get("task", ""),
        episode_id=ep.session.get("episode_id", ep.path.stem),
        images=images,
        image_times_ns=image_times,
        notes=notes,
        tactile=_stream(complete, taxels, "tactile deformation maps", ep),
        wrist=s[ROBOT_EE_POSE],
        joints=s[ROBOT_HAND_STATE],
        wrist_command=s[ROBOT_EE_COMMAND],
        joints_command=s[ROBOT_HAND_COMMAND],
        scene=dict(ep.metadata.get(SCENE, {})),
    )


__all__ = ["HUMAN", "ROBOT", "ArchiveError", "EpisodeRejected", "EpisodeStreams", "Stream",
           "read_streams"]  # fmt: skip
