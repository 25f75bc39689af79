"""Episode messages -> Rerun entities, and the blueprint that lays them out.

The live view (`capture/live.py`) and `uvta-review` (`capture/review.py`) both hand the same
protobuf messages (topic, message, capture time) to one `RerunLogger`, so a live capture and
a reviewed archive show the same entities in the same layout. Time is the `capture_time`
timeline: each message's estimated capture time, epoch ns.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from uvta.archive.topics import CAMERA, CAMERA_IMAGE, DIAGNOSTICS, EXO, FSR, TF, WRIST
from uvta.drivers.fsr_codec import ADC_MAX
from uvta.hand import FINGER_JOINTS, FINGERS, JOINT_NAMES
from uvta.ik import load_exo, load_hand

APP_ID = "uvta"
TIMELINE = "capture_time"

# Entity paths (the blueprint below points at them).
IMAGE = "camera/image"
_CAMERA_TOPIC = re.compile(r"/camera/([^/]+)/image")


def _image_entity(topic: str) -> str | None:
    """The entity of a camera's images: the wrist camera's IMAGE, another its own."""
    if topic == CAMERA_IMAGE:
        return IMAGE
    m = _CAMERA_TOPIC.fullmatch(topic)
    return camera_entity(m.group(1)) if m else None


def camera_entity(name: str) -> str:
    """Where a named camera other than the wrist camera is drawn."""
    return f"cameras/{name}/image"


def other_cameras(topics: Iterable[str]) -> list[str]:
    """The names of the cameras besides the wrist one among episode topics."""
    found = (_CAMERA_TOPIC.fullmatch(t) for t in topics if t != CAMERA_IMAGE)
    return sorted(m.group(1) for m in found if m)


HEATMAP = "tactile/fingertips"
HEATMAP_LABELS = "tactile/fingertips/names"
TAXELS = "tactile/taxels"
JOINTS = "exo/joints"
WORLD = "world"
WRIST_ENTITY = "world/wrist"
CAMERA_ENTITY = "world/wrist/camera"
EXO_HAND = "world/wrist/exo_hand"
EXO_TIPS = "world/wrist/exo_hand/tips"
#: Where the retargeted Sharpa Wave hand is drawn, from the `retarget` hook's joint angles.
SHARPA_HAND = "world/wrist/sharpa_hand"
SHARPA_JOINTS = "sharpa/joints"
HEALTH_STATUS = "health/status"
HEALTH_RATE = "health/rate"
HEALTH_DROPPED = "health/dropped"
EPISODE_INFO = "episode/info"

_FRAME_ENTITY = {WRIST: WRIST_ENTITY, CAMERA: CAMERA_ENTITY}  # /tf child frame -> entity
_FINGER_RGB = np.array(
    [[230, 80, 70], [240, 160, 40], [90, 190, 90], [70, 140, 230], [170, 100, 220]], np.uint8
)
# Heat colours from no pressure to full scale (dark blue, purple, red, orange, pale yellow).
_HEAT_STOPS = np.array(
    [[20, 20, 60], [110, 30, 130], [210, 50, 60], [250, 150, 30], [255, 245, 170]], float
)

#: Retargeting hook: the 22 exoskeleton angles (rad) and their capture time (ns) -> the 22
#: Sharpa Wave joint angles (rad), e.g. `ik.exo_retarget.ExoRetargeter`. Drawn at SHARPA_HAND
#: and plotted at SHARPA_JOINTS.
Retarget = Callable[[np.ndarray, int], np.ndarray]


@dataclass(frozen=True)
class Rates:
    """Most updates per second per kind of entity; None logs every message."""

    image_hz: float | None = 15.0  # the wrist camera
    series_hz: float | None = 60.0  # taxel and joint time series
    spatial_hz: float | None = 30.0  # heat map, hand drawing
    transform_hz: float | None = 30.0  # wrist and camera frames (and tracker samples)


LIVE_RATES = Rates()
REVIEW_RATES = Rates(image_hz=None, series_hz=None, spatial_hz=30.0, transform_hz=None)


class Decimator:
    """Keeps at most one update per period per key, by capture time."""

    # A sample is kept once 90% of the period has passed, so that jittered streams at an
    # integer multiple of the rate (a 30 fps camera shown at 15) keep every n-th sample.
    _SLACK = 0.9

    def __init__(self, rate_hz: float | None) -> None:
        self.period_ns = 0 if rate_hz is None else int(self._SLACK * 1e9 / rate_hz)
        self._last: dict[str, int] = {}

    def keep(self, key: str, time_ns: int) -> bool:
        """Whether an update of `key` at `time_ns` is due (time going back restarts)."""
        last = self._last.get(key)
        if last is not None and 0 <= time_ns - last < self.period_ns:
            return False
        self._last[key] = time_ns
        return True


@dataclass(frozen=True)
class DeviceStatus:
    """One device's health line, from a driver's Health or an archived DeviceHealth."""

    name: str
    state: str
    rate_hz: float
    received: int
    dropped: int
    crc_errors: int = 0
    message: str = ""


def heat_colors(values: np.ndarray) -> np.ndarray:
    """RGB (N, 3) uint8 heat colours of values in [0, 1]."""
    x = np.clip(values, 0.0, 1.0) * (len(_HEAT_STOPS) - 1)
    stops = np.arange(len(_HEAT_STOPS))
    return np.stack([np.interp(x, stops, _HEAT_STOPS[:, c]) for c in range(3)], 1).astype(np.uint8)


# The heat map is a small RGBA image, one pixel per taxel, drawn with nearest-neighbour
# magnification: fingertips side by side as on a right hand seen from the palm, thumb on the
# left and lower; in each 2x2 block regions 0/1 are distal (top), even regions radial (left).
_TIP_COL = np.array([0, 3, 6, 9, 12])
_TIP_ROW = np.array([4, 2, 1, 2, 3])
HEATMAP_SHAPE = (6, 14)  # rows, columns
_TAXEL_ROW = (_TIP_ROW[:, None] + np.array([0, 0, 1, 1])[None]).reshape(20)
_TAXEL_COL = (_TIP_COL[:, None] + np.array([0, 1, 0, 1])[None]).reshape(20)


def _rgba(values: np.ndarray) -> np.ndarray:
    """Heat colours packed as 0xRRGGBBAA (what rerun stores; skips its colour conversion)."""
    c = heat_colors(values).astype(np.uint32)
    return (c[:, 0] << 24) | (c[:, 1] << 16) | (c[:, 2] << 8) | 0xFF


def heatmap_image(level: np.ndarray) -> np.ndarray:
    """RGBA (6, 14, 4) image of 20 taxel levels in [0, 1], finger-major; gaps transparent."""
    img = np.zeros((*HEATMAP_SHAPE, 4), np.uint8)
    img[_TAXEL_ROW, _TAXEL_COL, :3] = heat_colors(level)
    img[_TAXEL_ROW, _TAXEL_COL, 3] = 255
    return img


def blueprint(live: bool, sharpa: bool = False, cameras: Sequence[str] = ()) -> rrb.Blueprint:
    """The layout: camera and pressure | 3-D hand and health | time series.

    `live` collapses the time panel; `sharpa` adds the retargeted joints' plot; `cameras`
    (named cameras besides the wrist one) become tabs beside the wrist camera.
    """
    window = rrb.VisibleTimeRange(
        TIMELINE,
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-10.0),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )

    def series(origin: str, name: str, legend: bool = False) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(
            origin=origin, name=name, time_ranges=window, plot_legend=rrb.PlotLegend(visible=legend)
        )

    layout = rrb.Horizontal(
        rrb.Vertical(
            rrb.Tabs(
                rrb.Spatial2DView(origin=IMAGE, name="wrist camera"),
                *(rrb.Spatial2DView(origin=camera_entity(n), name=f"{n} camera") for n in cameras),
            )
            if cameras
            else rrb.Spatial2DView(origin=IMAGE, name="wrist camera"),
            rrb.Spatial2DView(
                origin=HEATMAP,
                name="fingertip pressure (ADC 0-4095)",
                visual_bounds=rrb.VisualBounds2D(x_range=[-0.5, 14.5], y_range=[-0.2, 6.2]),
            ),
            row_shares=[3, 2],
        ),
        rrb.Vertical(
            rrb.Spatial3DView(
                origin=WORLD,
                name="hand in world (reference tracker)",
                eye_controls=rrb.EyeControls3D(
                    position=[0.0, -0.42, 0.32], look_target=[0.3, 0.05, 0.06], eye_up=[0, 0, 1]
                ),
            ),
            rrb.Tabs(
                rrb.TextDocumentView(origin=HEALTH_STATUS, name="devices"),
                series(HEALTH_RATE, "rate (Hz)", legend=True),
                series(HEALTH_DROPPED, "dropped", legend=True),
                rrb.TextDocumentView(origin=EPISODE_INFO, name="episode"),
            ),
            row_shares=[3, 2],
        ),
        rrb.Vertical(
            series(TAXELS, "taxels (ADC counts)"),
            series(JOINTS, "exo joints (rad)"),
            *([series(SHARPA_JOINTS, "Sharpa joints (rad)")] if sharpa else []),
        ),
        column_shares=[2, 2, 2],
    )
    return rrb.Blueprint(
        layout,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed" if live else "expanded", timeline=TIMELINE),
    )


def _stamp(ts: Any, fallback_ns: int) -> int:
    ns = int(ts.seconds) * 1_000_000_000 + int(ts.nanos)
    return ns or fallback_ns


class _Columns:
    """Rows of one multi-series scalar entity, sent as one column batch (one call, not N)."""

    def __init__(self, entity: str) -> None:
        self.entity = entity
        self.times: list[int] = []
        self.rows: list[np.ndarray] = []

    def add(self, time_ns: int, values: np.ndarray) -> int:
        self.times.append(time_ns)
        self.rows.append(values)
        return len(self.times)

    def send(self, rec: rr.RecordingStream) -> None:
        if not self.times:
            return
        stamps = np.array(self.times, dtype="datetime64[ns]")
        scalars = rr.Scalars.columns(scalars=np.concatenate(self.rows))
        lengths = [len(r) for r in self.rows]
        rec.send_columns(
            self.entity, [rr.TimeColumn(TIMELINE, timestamp=stamps)], scalars.partition(lengths)
        )
        self.times, self.rows = [], []


class RerunLogger:
    """Logs episode messages to one recording stream (call from one thread only).

    Time series are buffered and sent in column batches (`flush`, or every `batch_rows`):
    one rerun call per batch instead of one per row is most of the logging cost saved.
    """

    batch_rows = 256

    def __init__(
        self, rec: rr.RecordingStream, rates: Rates, retarget: Retarget | None = None
    ) -> None:
        self.rec = rec
        self.rates = rates
        self.retarget = retarget  # the IK hook; None draws no Sharpa hand
        # Both hands are drawn from the real kinematic models: the exoskeleton's chains from its
        # encoders, the Sharpa hand's from its URDF (palm frame).
        self._exo_model = load_exo()
        self._hand_model = load_hand()
        self._image = Decimator(rates.image_hz)
        self._series = Decimator(rates.series_hz)
        self._spatial = Decimator(rates.spatial_hz)
        self._transform = Decimator(rates.transform_hz)
        self._pressure = np.zeros(5)  # latest per-finger pressure, 0..1, for the 3-D tips
        self._poses: dict[str, tuple[float, ...]] = {}  # last transform logged per entity
        self._columns = {e: _Columns(e) for e in (TAXELS, JOINTS, SHARPA_JOINTS)}
        self.logged = 0

    def flush(self) -> None:
        """Send the buffered time-series rows."""
        for c in self._columns.values():
            c.send(self.rec)

    def _series_row(self, entity: str, time_ns: int, values: np.ndarray) -> None:
        c = self._columns[entity]
        if c.add(time_ns, values) >= self.batch_rows:
            c.send(self.rec)

    def log_static(self) -> None:
        """Names, colours, frames and the heat-map layout, once per recording."""
        log = self.rec.log
        log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, rr.TransformAxes3D(0.1), static=True)
        log(WRIST_ENTITY, rr.TransformAxes3D(0.05), static=True)
        log(CAMERA_ENTITY, rr.TransformAxes3D(0.03), static=True)
        taxel_names = [f"{f} {r}" for f in FINGERS for r in range(4)]
        shades = np.array([1.0, 0.8, 0.6, 0.45])
        taxel_rgb = (_FINGER_RGB[:, None, :] * shades[None, :, None]).reshape(20, 3)
        log(
            TAXELS,
            rr.SeriesLines(names=taxel_names, colors=taxel_rgb.astype(np.uint8)),
            static=True,
        )
        joint_finger = [f for f, idx in enumerate(FINGER_JOINTS) for _ in idx]
        log(
            JOINTS,
            rr.SeriesLines(names=list(JOINT_NAMES), colors=_FINGER_RGB[joint_finger]),
            static=True,
        )
        log(SHARPA_JOINTS, rr.SeriesLines(names=list(JOINT_NAMES)), static=True)
        self._log_hand_style(EXO_HAND, _FINGER_RGB)
        if self.retarget is not None:
            self._log_hand_style(SHARPA_HAND, np.full((5, 3), 200, np.uint8))
        names_at = np.stack([_TIP_COL + 1.0, _TIP_ROW - 0.45], 1)  # above each fingertip
        labels = rr.Points2D(names_at, radii=0.02, labels=list(FINGERS), show_labels=True)
        log(HEATMAP_LABELS, labels, static=True)
        # Format and filter once; each update then carries only the 336 pixel bytes.
        rows, cols = HEATMAP_SHAPE
        fmt = rr.components.ImageFormat(cols, rows, color_model="RGBA", channel_datatype="U8")
        log(HEATMAP, rr.Image.from_fields(format=fmt, magnification_filter="Nearest"), static=True)

    def log_episode_info(self, metadata: dict[str, dict[str, str]]) -> None:
        """The episode's session and summary records as a text panel."""
        lines = ["| record | key | value |", "|---|---|---|"]
        for record in ("uvta.session", "uvta.summary"):
            for k, v in sorted(metadata.get(record, {}).items()):
                if k != "rig":  # the rig description is long JSON; it stays in the file
                    lines.append(f"| {record} | {k} | {v.replace('|', '/')} |")
        doc = rr.TextDocument("\n".join(lines), media_type="text/markdown")
        self.rec.log(EPISODE_INFO, doc, static=True)

    def log(self, topic: str, message: Any, time_ns: int) -> None:
        """One episode message at its capture time (epoch ns); decimated per entity kind."""
        if topic == FSR:
            self._fsr(message, time_ns)
        elif topic == EXO:
            self._exo(message, time_ns)
        elif (entity := _image_entity(topic)) is not None:
            if self._image.keep(topic, time_ns):
                self.at_time(_stamp(message.timestamp, time_ns))
                media = "image/jpeg" if message.format.lower() in ("jpeg", "jpg") else None
                self.rec.log(
                    entity, rr.EncodedImage(contents=bytes(message.data), media_type=media)
                )
                self.logged += 1
        elif topic == TF:
            if self._transform.keep(topic, time_ns):
                self._tf(message, time_ns)
        elif topic == DIAGNOSTICS:
            self.at_time(_stamp(message.timestamp, time_ns))
            self.log_health([_status(d) for d in message.devices])

    def log_health(self, devices: Iterable[DeviceStatus], extra: str = "") -> None:
        """Per-device rate and drops as series, and a status table (at the current time)."""
        rows = ["| device | state | rate/s | received | dropped | CRC | message |"]
        rows.append("|---|---|---:|---:|---:|---:|---|")
        for d in devices:
            key = re.sub(r"[^A-Za-z0-9_-]", "_", d.name)  # camera/wrist -> camera_wrist
            self.rec.log(f"{HEALTH_RATE}/{key}", rr.Scalars([d.rate_hz]))
            self.rec.log(f"{HEALTH_DROPPED}/{key}", rr.Scalars([float(d.dropped)]))
            flag = d.state if d.state == "running" else f"**{d.state.upper()}**"
            rows.append(
                f"| {d.name} | {flag} | {d.rate_hz:.0f} | {d.received} | {d.dropped} "
                f"| {d.crc_errors} | {d.message.replace('|', '/')} |"
            )
        text = "\n".join(rows) + (f"\n\n{extra}" if extra else "")
        self.rec.log(HEALTH_STATUS, rr.TextDocument(text, media_type="text/markdown"))
        self.logged += 1

    # -- per topic ----------------------------------------------------------------------------
    def at_time(self, time_ns: int) -> None:
        """Set the capture time (epoch ns) of the next logs."""
        self.rec.set_time(TIMELINE, timestamp=np.datetime64(int(time_ns), "ns"))

    def _fsr(self, m: Any, time_ns: int) -> None:
        series, spatial = self._series.keep(FSR, time_ns), self._spatial.keep(FSR, time_ns)
        if not (series or spatial):
            return
        counts = np.asarray(m.counts, dtype=float)
        if counts.size != 20:
            return
        t = _stamp(m.timestamp, time_ns)
        if series:
            self._series_row(TAXELS, t, counts)
        if spatial:
            self.at_time(t)
            level = counts / ADC_MAX
            self._pressure = level.reshape(5, 4).max(1)
            self.rec.log(HEATMAP, rr.Image.from_fields(buffer=heatmap_image(level).tobytes()))
        self.logged += 1

    def _exo(self, m: Any, time_ns: int) -> None:
        series, spatial = self._series.keep(EXO, time_ns), self._spatial.keep(EXO, time_ns)
        if not (series or spatial):
            return
        angles = np.asarray(m.angles, dtype=float)
        if angles.size != len(JOINT_NAMES):
            return
        t = _stamp(m.timestamp, time_ns)
        if series:
            self._series_row(JOINTS, t, angles)
        if spatial:
            self.at_time(t)
            pts = self._exo_model.chain_points(angles)
            self.rec.log(EXO_HAND, rr.LineStrips3D.from_fields(strips=pts))
            p = self._pressure
            radii = (0.004 + 0.008 * p).astype(np.float32)
            ends = np.array([c[-1] for c in pts])
            tips = rr.Points3D.from_fields(positions=ends, radii=radii, colors=_rgba(p))
            self.rec.log(EXO_TIPS, tips)
            if self.retarget is not None:
                q = np.asarray(self.retarget(angles, t), dtype=float)
                strips = self._hand_model.chain_points(q)
                self.rec.log(SHARPA_HAND, rr.LineStrips3D.from_fields(strips=strips))
                self._series_row(SHARPA_JOINTS, t, q)
        self.logged += 1

    def _log_hand_style(self, entity: str, rgb: np.ndarray) -> None:
        # The palm and the colours never change: static, so that each update is the strips only.
        model = (
            self._exo_model.chain_points if entity == EXO_HAND else self._hand_model.chain_points
        )
        bases = np.array([c[1] for c in model(np.zeros(len(JOINT_NAMES)))])
        palm = np.vstack([[0.0, 0.0, 0.0], bases, [0.0, 0.0, 0.0]])
        grey = np.array([180, 180, 180], np.uint8)
        self.rec.log(
            f"{entity}/palm", rr.LineStrips3D([palm], radii=0.003, colors=grey), static=True
        )
        self.rec.log(entity, rr.LineStrips3D.from_fields(radii=0.003, colors=rgb), static=True)

    def _tf(self, m: Any, time_ns: int) -> None:
        for tf in m.transforms:
            entity = _FRAME_ENTITY.get(tf.child_frame_id)
            if entity is None:
                continue
            self.at_time(_stamp(tf.timestamp, time_ns))
            t, r = tf.translation, tf.rotation
            pose = (t.x, t.y, t.z, r.x, r.y, r.z, r.w)
            if self._poses.get(entity) == pose:
                continue  # the calibrated camera mount: logged once, not at the tracker rate
            self._poses[entity] = pose
            self.rec.log(entity, rr.Transform3D(translation=pose[:3], quaternion=pose[3:]))
        self.logged += 1


def _status(d: Any) -> DeviceStatus:
    return DeviceStatus(d.name, d.state, d.rate_hz, d.received, d.dropped, d.crc_errors, d.message)
