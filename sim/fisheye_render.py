"""A synthetic wrist fisheye view of the scripted scene, drawn with OpenCV.

The camera sits at `scene.wrist_pose(t) @ WRIST_T_CAMERA`; 3-D points go through the
Kannala-Brandt fisheye model (`cv2.fisheye.projectPoints`), the same model calibration
estimates. That model only maps points in front of the lens (z > 0), so geometry is clipped
at the camera plane and the drawn field of view is 180 degrees of the lens's ~190.
Flat colours and painter's order: plausible, cheap and deterministic, not photo-real.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from uvta.sim.scene import CUP_HEIGHT, CUP_RADIUS, WRIST_T_CAMERA, Scene, finger_points

# Colours, BGR. The glove is a saturated green nothing else in the scene uses, so a test (or a
# segmentation check) can find it by hue.
CONTAINER_BGR = (170, 110, 40)
CONTAINER_INSIDE_BGR = (110, 70, 25)
GLOVE_BGR = (60, 200, 60)
GLOVE_EDGE_BGR = (30, 120, 30)
#: Hand colours (fill, edge) by `Scene.glove`: the two gloves of the paper's dataset, the
#: green one, and the robot's grey hand.
HAND_BGR = {
    "green": (GLOVE_BGR, GLOVE_EDGE_BGR),
    "black": ((38, 38, 42), (12, 12, 12)),
    "white": ((228, 228, 225), (150, 150, 150)),
    "robot": ((150, 145, 140), (70, 70, 75)),
}

CONTAINER_RADIUS = 0.07  # the target container is a bowl-like cylinder
CONTAINER_HEIGHT = 0.06
_TABLE_X = (-0.25, 1.05)  # table top extent in world (m)
_TABLE_Y = (-0.55, 0.75)
_CHECKER = 0.10  # checker square size (m)
_EDGE_STEPS = 12  # points per straight edge: straight lines bend in a fisheye image
_RIM_POINTS = 48
_NEAR = 1e-3  # clip plane in front of the lens (m)
_SHIFT = 4  # fixed-point bits for OpenCV polygon drawing (1/16 px)

Draw = Callable[[np.ndarray], None]


@dataclass(frozen=True)
class FisheyeIntrinsics:
    """Kannala-Brandt camera: 3x3 K, 4 distortion coefficients D, image size."""

    width: int
    height: int
    K: np.ndarray
    D: np.ndarray

    @classmethod
    def default(cls, width: int = 640, height: int = 480) -> FisheyeIntrinsics:
        """A plausible ~190 degree lens: the image circle slightly cropped top and bottom."""
        f = 150.0 * width / 640.0  # about 250 px of radius at 95 degrees for 640x480
        k = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
        return cls(width, height, k, np.array([0.02, -0.006, 0.001, -0.0002]))

    def radius_at(self, theta: float) -> float:
        """Image radius (px, along x) of a ray at `theta` rad off the optical axis."""
        k1, k2, k3, k4 = self.D
        t2 = theta * theta
        return float(self.K[0, 0] * theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))))


def project(intr: FisheyeIntrinsics, points_cam: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) of camera-frame points (N, 3) with z > 0."""
    if len(points_cam) == 0:
        return np.zeros((0, 2))
    obj = np.ascontiguousarray(points_cam, dtype=np.float64).reshape(-1, 1, 3)
    img, _ = cv2.fisheye.projectPoints(obj, np.zeros(3), np.zeros(3), intr.K, intr.D)
    return img.reshape(-1, 2)


def clip_polygon(poly: np.ndarray, near: float = _NEAR) -> np.ndarray:
    """The part of a camera-frame polygon (N, 3) in front of the plane z = near."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        a_in, b_in = a[2] >= near, b[2] >= near
        if a_in:
            out.append(a)
        if a_in != b_in:
            s = (near - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out).reshape(-1, 3)


def _subdivide(polys: np.ndarray, steps: int) -> np.ndarray:
    """(M, N, 3) closed camera-frame polygons -> (M, N * steps, 3) with points along edges.

    Points are spaced evenly in viewing angle rather than in length, so an edge passing close
    to the lens (a clipped table edge spanning half the view) still bends smoothly.
    """
    nxt = np.roll(polys, -1, axis=1)
    na = np.linalg.norm(polys, axis=2)[:, :, None]
    nb = np.linalg.norm(nxt, axis=2)[:, :, None]
    cos = np.einsum("mnk,mnk->mn", polys, nxt)[:, :, None] / (na * nb)
    ang = np.arccos(np.clip(cos, -1.0, 1.0))
    u = (np.arange(steps) / steps)[None, None, :]
    # slerp weights of the two end directions (plain lerp when the edge is seen end-on)
    small = ang < 1e-6
    wa = np.where(small, 1.0 - u, np.sin((1.0 - u) * ang))
    wb = np.where(small, u, np.sin(u * ang))
    s = (wb / nb) / (wa / na + wb / nb)  # where that direction meets the edge
    pts = polys[:, :, None, :] + s[..., None] * (nxt - polys)[:, :, None, :]
    return pts.reshape(len(polys), -1, 3)


def _fixed(px: np.ndarray) -> np.ndarray:
    return np.round(px * (1 << _SHIFT)).astype(np.int32)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """4x4 world pose of a camera optical frame (z forward, y down) at `eye` facing `target`,
    its image upright (world z up)."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    m[:3, 3] = eye
    return m


#: The simulated rig's scene camera: fixed on a stand in front of the table, looking at it.
SCENE_CAMERA_POSE = look_at(np.array([0.6, -0.35, 0.35]), np.array([0.3, 0.0, 0.08]))


class FisheyeRenderer:
    """Draws the wrist camera's view of `scene` at time t as a BGR image (or, with
    `fixed_pose`, the view of a camera standing still there: a scene camera)."""

    def __init__(
        self,
        scene: Scene,
        intrinsics: FisheyeIntrinsics | None = None,
        fixed_pose: np.ndarray | None = None,
    ) -> None:
        self.scene = scene
        self.intrinsics = intrinsics or FisheyeIntrinsics.default()
        self.fixed_pose = fixed_pose
        self._camera_t_wrist = np.linalg.inv(WRIST_T_CAMERA)
        self._background = self._make_background()
        self._table = self._table_polygon()
        self._checkers = self._checker_squares()
        ang = np.linspace(0.0, 2 * np.pi, _RIM_POINTS, endpoint=False)
        self._circle = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)

    def camera_pose(self, t: float) -> np.ndarray:
        """4x4 pose of the camera (optical frame) in world at time t."""
        if self.fixed_pose is not None:
            return self.fixed_pose
        return self.scene.wrist_pose(t) @ WRIST_T_CAMERA

    def render(self, t: float) -> np.ndarray:
        """The (height, width, 3) uint8 BGR image the wrist camera sees at time t."""
        img = self._background.copy()
        cycle = self.scene.cycle(t)
        camera_t_world = np.linalg.inv(self.camera_pose(t))
        self._draw_table(img, camera_t_world, cycle.table_bgr)
        cup_inside = tuple(int(c * 0.58) for c in cycle.cup_bgr)  # opaque: water never shows
        container = np.eye(4)
        container[:3, 3] = cycle.target
        items = [
            self._cylinder_item(camera_t_world, container, CONTAINER_RADIUS,
                                CONTAINER_HEIGHT, CONTAINER_BGR, CONTAINER_INSIDE_BGR),
            self._cylinder_item(camera_t_world, self.scene.cup_pose(t), CUP_RADIUS, CUP_HEIGHT,
                                cycle.cup_bgr, cup_inside),
            *self._finger_items(t),
        ]  # fmt: skip
        for _, draw in sorted((it for it in items if it is not None), key=lambda it: -it[0]):
            draw(img)
        return img

    # -- static parts ------------------------------------------------------------------------

    def _make_background(self) -> np.ndarray:
        """A dim room inside the image circle (vignetted towards the rim), black outside it."""
        intr = self.intrinsics
        h, w = intr.height, intr.width
        v, u = np.mgrid[0:h, 0:w].astype(np.float32)
        cx, cy = intr.K[0, 2], intr.K[1, 2]
        r = np.hypot((u - cx) / intr.K[0, 0], (v - cy) / intr.K[1, 1]) * intr.K[0, 0]
        r90 = intr.radius_at(np.pi / 2)
        shade = np.clip(1.0 - 0.55 * (r / r90) ** 2, 0.0, 1.0)
        img = np.empty((h, w, 3), np.float32)
        for c, level in enumerate((95.0, 88.0, 80.0)):
            img[..., c] = level * shade
        img[r > r90] = 0.0
        return img.astype(np.uint8)

    def _table_polygon(self) -> np.ndarray:
        (x0, x1), (y0, y1) = _TABLE_X, _TABLE_Y
        return np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])

    def _checker_squares(self) -> np.ndarray:
        """Corners (M, 4, 3) of the dark checker squares on the table top."""
        xs = np.arange(_TABLE_X[0], _TABLE_X[1] - 1e-9, _CHECKER)
        ys = np.arange(_TABLE_Y[0], _TABLE_Y[1] - 1e-9, _CHECKER)
        quads = [
            [[x, y, 0.0], [x + _CHECKER, y, 0.0], [x + _CHECKER, y + _CHECKER, 0.0],
             [x, y + _CHECKER, 0.0]]
            for i, x in enumerate(xs) for j, y in enumerate(ys) if (i + j) % 2 == 0
        ]  # fmt: skip
        return np.array(quads)

    # -- drawing -----------------------------------------------------------------------------

    def _to_camera(self, camera_t_x: np.ndarray, pts: np.ndarray) -> np.ndarray:
        return pts @ camera_t_x[:3, :3].T + camera_t_x[:3, 3]

    def _polygons_px(self, polys: np.ndarray) -> list[np.ndarray]:
        """Clip, subdivide and project camera-frame polygons (M, N, 3) in a few array calls."""
        z = polys[..., 2] >= _NEAR
        groups: dict[int, list[np.ndarray]] = {}
        for poly in polys[z.any(axis=1) & ~z.all(axis=1)]:  # crossing the lens plane
            clipped = clip_polygon(poly)
            if len(clipped) >= 3:
                groups.setdefault(len(clipped), []).append(clipped)
        batches = [polys[z.all(axis=1)]] + [np.array(g) for g in groups.values()]
        dense = [_subdivide(b, _EDGE_STEPS) for b in batches if len(b)]
        if not dense:
            return []
        px = project(self.intrinsics, np.concatenate([d.reshape(-1, 3) for d in dense]))
        out, k = [], 0
        for d in dense:
            n = d.shape[0] * d.shape[1]
            out.extend(_fixed(px[k : k + n]).reshape(d.shape[0], d.shape[1], 2))
            k += n
        return out

    def _draw_table(
        self, img: np.ndarray, camera_t_world: np.ndarray, colour: tuple[int, int, int]
    ) -> None:
        table = self._polygons_px(self._to_camera(camera_t_world, self._table)[None])
        if not table:
            return  # looking away from the table
        cv2.fillPoly(img, table, colour, cv2.LINE_AA, _SHIFT)
        squares = self._polygons_px(self._to_camera(camera_t_world, self._checkers))
        if squares:
            checker = tuple(int(c * 0.78) for c in colour)
            cv2.fillPoly(img, squares, checker, cv2.LINE_AA, _SHIFT)

    def _cylinder_item(
        self,
        camera_t_world: np.ndarray,
        world_t_obj: np.ndarray,
        radius: float,
        height: float,
        colour: tuple[int, int, int],
        inside: tuple[int, int, int],
    ) -> tuple[float, Draw] | None:
        """(depth, draw) for an open-top cylinder standing on its base at the pose origin."""
        camera_t_obj = camera_t_world @ world_t_obj
        rim = self._circle * radius
        bottom = self._to_camera(camera_t_obj, rim)
        top = self._to_camera(camera_t_obj, rim + np.array([0.0, 0.0, height]))
        pts = np.concatenate([bottom, top])
        keep = pts[:, 2] >= _NEAR
        if keep.sum() < 3:
            return None
        hull = cv2.convexHull(_fixed(project(self.intrinsics, pts[keep])).reshape(-1, 1, 2))
        axis_top = camera_t_obj[:3, :3] @ [0.0, 0.0, height] + camera_t_obj[:3, 3]
        # The opening shows when the lens is above the rim plane (on the axis side).
        sees_top = float(np.dot(-axis_top, camera_t_obj[:3, 2])) > 0.0
        top_px = _fixed(project(self.intrinsics, top)) if (top[:, 2] >= _NEAR).all() else None
        depth = float(np.linalg.norm(camera_t_obj[:3, 3] + 0.5 * (axis_top - camera_t_obj[:3, 3])))

        def draw(img: np.ndarray) -> None:
            cv2.fillConvexPoly(img, hull, colour, cv2.LINE_AA, _SHIFT)
            edge = tuple(int(c * 0.6) for c in colour)
            cv2.polylines(img, [hull], True, edge, 1, cv2.LINE_AA, _SHIFT)
            if top_px is not None:
                if sees_top:
                    cv2.fillPoly(img, [top_px], inside, cv2.LINE_AA, _SHIFT)
                cv2.polylines(img, [top_px], True, edge, 1, cv2.LINE_AA, _SHIFT)

        return depth, draw

    def _finger_items(self, t: float) -> list[tuple[float, Draw]]:
        """One (depth, draw) per phalanx and knuckle-bar link, in the glove colour."""
        pts_w = finger_points(self.scene.joints(t))  # (5, 4, 3) wrist frame
        camera_t_wrist = self._camera_t_wrist  # the wrist camera rides on the wrist
        if self.fixed_pose is not None:  # a camera standing still sees the wrist move
            camera_t_wrist = np.linalg.inv(self.fixed_pose) @ self.scene.wrist_pose(t)
        pts = self._to_camera(camera_t_wrist, pts_w.reshape(-1, 3)).reshape(5, 4, 3)
        ends = [(pts[f, k], pts[f, k + 1]) for f in range(5) for k in range(3)]
        ends += [(pts[f, 0], pts[f + 1, 0]) for f in range(1, 4)]  # knuckle bar
        ends = [(a, b) for a, b in ends if a[2] >= _NEAR and b[2] >= _NEAR]
        if not ends:
            return []
        px = _fixed(project(self.intrinsics, np.array(ends).reshape(-1, 3))).reshape(-1, 2, 2)
        f_px = self.intrinsics.K[0, 0]
        items = []
        for (a, b), seg in zip(ends, px, strict=True):
            depth = float(np.linalg.norm(0.5 * (a + b)))
            # A gloved finger is ~18 mm thick: its image width shrinks with distance.
            thick = int(np.clip(0.018 * f_px / max(depth, 1e-3), 2, 60))
            items.append((depth, self._phalanx_draw(seg, thick, *HAND_BGR[self.scene.glove])))
        return items

    @staticmethod
    def _phalanx_draw(
        seg: np.ndarray, thick: int, fill: tuple[int, int, int], edge: tuple[int, int, int]
    ) -> Draw:
        p, q = (int(seg[0, 0]), int(seg[0, 1])), (int(seg[1, 0]), int(seg[1, 1]))

        def draw(img: np.ndarray) -> None:
            cv2.line(img, p, q, edge, thick + 2, cv2.LINE_8, _SHIFT)
            cv2.line(img, p, q, fill, thick, cv2.LINE_AA, _SHIFT)

        return draw
