"""The hand vocabulary every room shares: finger names, the 22 Sharpa Wave joints, their limits.

One word for each finger everywhere (the vendor's descriptions say "pinky" for the little
finger; `ik.hand` translates when it reads one of their files). The joint order is the Sharpa
Wave hand's own: thumb CMC_FE, CMC_AA, MCP_FE, MCP_AA, IP; index, middle and ring MCP_FE,
MCP_AA, PIP, DIP; little CMC, MCP_FE, MCP_AA, PIP, DIP.
"""

from __future__ import annotations

import numpy as np

FINGERS = ("thumb", "index", "middle", "ring", "little")

JOINT_NAMES = (
    "thumb_CMC_FE", "thumb_CMC_AA", "thumb_MCP_FE", "thumb_MCP_AA", "thumb_IP",
    "index_MCP_FE", "index_MCP_AA", "index_PIP", "index_DIP",
    "middle_MCP_FE", "middle_MCP_AA", "middle_PIP", "middle_DIP",
    "ring_MCP_FE", "ring_MCP_AA", "ring_PIP", "ring_DIP",
    "little_CMC", "little_MCP_FE", "little_MCP_AA", "little_PIP", "little_DIP",
)  # fmt: skip

#: Joint limits of the Sharpa Wave right hand (rad), same order (the vendor's published limits;
#: `ik/sharpa_wave.urdf` carries the same numbers and a test holds them equal).
JOINT_LOWER = np.concatenate(
    [
        [-0.1745, -0.3491, -0.5236, -0.3491, 0.0],
        [-0.1745, -0.3491, 0.0, 0.0] * 3,
        [0.0, -0.1745, -0.3491, 0.0, 0.0],
    ]
)
JOINT_UPPER = np.concatenate(
    [
        [1.9199, 0.3491, 1.3963, 0.3491, 1.7453],
        [1.5708, 0.3491, 1.7453, 1.3963] * 3,
        [0.2618, 1.5708, 0.3491, 1.7453, 1.3963],
    ]
)
JOINT_LOWER.setflags(write=False)
JOINT_UPPER.setflags(write=False)

#: Joint indices of each finger (the little finger has its extra CMC joint first).
FINGER_JOINTS = (
    (0, 1, 2, 3, 4),
    (5, 6, 7, 8),
    (9, 10, 11, 12),
    (13, 14, 15, 16),
    (17, 18, 19, 20, 21),
)

#: The vendor's word for a finger where it differs from ours (their URDF and MJCF names).
VENDOR_FINGER_WORDS = {"little": "pinky"}
