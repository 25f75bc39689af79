"""Hand kinematics and retargeting to the Sharpa Wave hand."""

from ik.exo_fk import ExoModel, load_exo
from ik.hand import HandModel, load_hand
from ik.solver import SharpaIK, SolveStatus

__all__ = ["ExoModel", "HandModel", "SharpaIK", "SolveStatus", "load_exo", "load_hand"]
