"""Closed-form rotation conversions of the /tf path agree with scipy's."""

import numpy as np
from scipy.spatial.transform import Rotation

from uvta.archive.topics import matrix_quat
from uvta.capture.messages import _pose_matrix
from uvta.drivers.base import TrackerPose


def test_quaternion_and_matrix_conversions_match_scipy() -> None:
    for i in range(500):
        q = Rotation.random(random_state=i).as_quat()
        m = np.eye(4)
        m[:3, :3] = Rotation.from_quat(q).as_matrix()
        expected = q if q[3] >= 0 else -q
        assert np.allclose(matrix_quat(m), expected, atol=1e-9)
        p = _pose_matrix(TrackerPose("wrist", "LHR-1", np.array([1.0, 2.0, 3.0]), q))
        assert np.allclose(p[:3, :3], m[:3, :3], atol=1e-9)
        assert np.allclose(p[:3, 3], [1.0, 2.0, 3.0])
