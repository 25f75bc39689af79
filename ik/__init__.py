"""Hand kinematics and retargeting to the Sharpa Wave hand."""

from uvta.ik.exo_fk import ExoModel, load_exo
from uvta.ik.exo_retarget import ExoRetargeter, frame_dt
from uvta.ik.hand import HandModel, load_hand
from uvta.ik.solver import SharpaIK, SolveStatus

__all__ = [
    "ExoModel",
    "ExoRetargeter",
    "HandModel",
    "SharpaIK",
    "SolveStatus",
    "frame_dt",
    "load_exo",
    "load_hand",
]
