"""Retargeting weights and the soft joint couplings, read from a TOML file.

Residual units: fingertip positions and thumb-to-finger vectors in millimetres, so a weight
of 1 makes 1 mm cost 1; direction and coupling weights say how many millimetres of
fingertip error one unit (of direction, or one radian) is worth; the temporal weight comes
from a joint speed (see `Weights.temporal`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from uvta.hand import JOINT_NAMES
from uvta.tomlsection import read_toml, section

DEFAULT_CONFIG = Path(__file__).with_name("retarget.toml")


class RetargetConfigError(ValueError):
    """A retargeting config problem: which file, which key, what to do."""


@dataclass(frozen=True)
class Weights:
    """Weights of the IK residual terms (see the module docstring for units)."""

    position: float = 1.0
    vector: float = 0.5  # thumb-to-finger vectors, always on
    pinch: float = 4.0  # added to `vector` as a pinch closes
    pinch_near: float = 0.015  # m: thumb-finger distance with the full pinch weight
    pinch_far: float = 0.045  # m: distance from which the pinch weight is zero
    direction: float = 5.0  # fingertip direction (z axis), when target poses are given
    # Towards the previous solution: a joint step of joint_speed * dt costs as much as 1 mm
    # of fingertip error, so the weight is 1 / (joint_speed * dt) mm per rad, where dt is
    # the time since the previous frame (1 / frame_rate unless the caller says).
    joint_speed: float = 12.0  # rad/s, about the Sharpa Wave joints' own velocity limits
    frame_rate: float = 30.0  # Hz

    def __post_init__(self) -> None:
        if self.joint_speed <= 0.0 or self.frame_rate <= 0.0:
            raise ValueError("joint_speed and frame_rate must be positive")

    @property
    def frame_dt(self) -> float:
        """s, the nominal frame period: the time step when the caller gives none."""
        return 1.0 / self.frame_rate

    def temporal(self, dt: float | None = None) -> float:
        """The temporal weight, mm per rad, for a frame dt seconds after the previous one."""
        return 1.0 / (self.joint_speed * (self.frame_dt if dt is None else dt))


@dataclass(frozen=True)
class Coupling:
    """A soft linear coupling: weight * (sum of coef * joint - offset) is a residual."""

    name: str
    coefficients: dict[str, float]
    offset: float = 0.0
    weight: float = 1.0


@dataclass(frozen=True)
class SolverSettings:
    """Stopping rules of the per-frame solve."""

    max_iter: int = 25
    tol: float = 1e-4  # projected gradient inf-norm (mm^2 per rad)
    ftol_abs: float = 1e-6  # mm^2: a full step promising less than this ends the solve...
    ftol_rel: float = 1e-3  # ...or less than this fraction of the objective
    ftol_stall: float = 1e-3  # an accepted step gaining less than this fraction ends it
    min_step: float = 1e-9  # rad: a step below this ends the solve
    fallback: bool = True  # retry a failed solve with ipopt
    # Rate limit: a step dt seconds after the previous one (the solve's dt, else the nominal
    # frame period) moves each joint by at most this fraction of its URDF velocity limit
    # times dt; 0 turns it off.
    speed_limit: float = 0.8
    qpsol: str = "daqp"  # QP of each step: "daqp" (compiled from CasADi's copy) or "qrqp"

    def __post_init__(self) -> None:
        if self.qpsol not in ("daqp", "qrqp"):
            raise ValueError(f"qpsol must be 'daqp' or 'qrqp', got {self.qpsol!r}")
        if self.speed_limit < 0.0:
            raise ValueError(f"speed_limit must be 0 (off) or positive, got {self.speed_limit}")
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be at least 1, got {self.max_iter}")


@dataclass(frozen=True)
class RetargetConfig:
    """Everything that shapes the IK problem besides the hand model."""

    weights: Weights = field(default_factory=Weights)
    couplings: tuple[Coupling, ...] = ()
    solver: SolverSettings = field(default_factory=SolverSettings)


def load_config(path: str | Path | None = None) -> RetargetConfig:
    """Read a retargeting TOML file (default: the project's `retarget.toml`)."""
    path = Path(path) if path is not None else DEFAULT_CONFIG
    doc, text = read_toml(path, lambda why: RetargetConfigError(f"retarget config {path}: {why}"))
    unknown = set(doc) - {"weights", "solver", "coupling"}
    if unknown:
        raise RetargetConfigError(
            f"retarget config {path}: unknown section {sorted(unknown)[0]!r}; "
            "expected [weights], [solver] and [[coupling]]"
        )
    where = f"retarget config {path}"
    weights = section(Weights, doc.get("weights", {}), "weights", error=RetargetConfigError,
                      where=where, text=text)  # fmt: skip
    solver = section(SolverSettings, doc.get("solver", {}), "solver", error=RetargetConfigError,
                     where=where, text=text)  # fmt: skip
    couplings = tuple(_coupling(c, k, path) for k, c in enumerate(doc.get("coupling", [])))
    return RetargetConfig(weights, couplings, solver)


def _coupling(doc: dict[str, Any], k: int, path: Path) -> Coupling:
    where = f"retarget config {path}: [[coupling]] #{k + 1}"
    name = doc.get("name", f"coupling{k + 1}")
    coefficients = doc.get("joints")
    if not isinstance(coefficients, dict) or not coefficients:
        raise RetargetConfigError(f"{where} ({name}) needs joints = {{ name = coefficient }}")
    for joint, coef in coefficients.items():
        if joint not in JOINT_NAMES:
            raise RetargetConfigError(
                f"{where} ({name}): unknown joint {joint!r}; use the reference joint names"
            )
        if not isinstance(coef, (int, float)) or isinstance(coef, bool):
            raise RetargetConfigError(f"{where} ({name}): coefficient of {joint} must be a number")
    extra = set(doc) - {"name", "joints", "offset", "weight"}
    if extra:
        raise RetargetConfigError(f"{where} ({name}): unknown key {sorted(extra)[0]!r}")
    return Coupling(
        name,
        {j: float(c) for j, c in coefficients.items()},
        float(doc.get("offset", 0.0)),
        float(doc.get("weight", 1.0)),
    )
