"""gem_core.ingest.tf_tree: REP 103's optical-in-body rotation and composing /tf_static chains."""

from __future__ import annotations

import numpy as np
import pytest

from gem_core.geometry import rotation_from_quat_wxyz
from gem_core.ingest.tf_tree import OPTICAL_IN_BODY, OPTICAL_IN_BODY_WXYZ, StaticTransforms, optical_frame


def test_optical_in_body_is_rep_103():
    r = rotation_from_quat_wxyz(OPTICAL_IN_BODY_WXYZ)
    np.testing.assert_allclose(r, OPTICAL_IN_BODY, atol=1e-12)
    # optical z (viewing direction) = body x (forward); optical x (right) = body -y; optical y (down) = body -z
    np.testing.assert_allclose(OPTICAL_IN_BODY @ [0, 0, 1], [1, 0, 0])
    np.testing.assert_allclose(OPTICAL_IN_BODY @ [1, 0, 0], [0, -1, 0])
    np.testing.assert_allclose(OPTICAL_IN_BODY @ [0, 1, 0], [0, 0, -1])
    assert optical_frame("cam_front") == "cam_front_optical_frame"


def test_chains_compose_and_unknown_frames_are_none():
    body = np.eye(4)
    body[:3, 3] = [1.5, 0.0, 1.6]                    # camera 1.5 m ahead, 1.6 m up, looking forward
    optical = np.eye(4)
    optical[:3, :3] = OPTICAL_IN_BODY
    tree = StaticTransforms()
    tree.add("base_link", "cam_front", body)
    tree.add("/cam_front", "cam_front_optical_frame", optical)
    t = tree.lookup("base_link", "cam_front_optical_frame")
    # a point 10 m in front of the camera (optical z) is 11.5 m ahead of base_link, 1.6 m up
    np.testing.assert_allclose(t @ [0, 0, 10, 1], [11.5, 0, 1.6, 1])
    np.testing.assert_allclose(tree.lookup("base_link", "base_link"), np.eye(4))
    assert tree.lookup("base_link", "cam_back_optical_frame") is None
    assert tree.lookup("odom", "cam_front_optical_frame") is None
    tree.add("a", "b", np.eye(4))
    tree.add("b", "a", np.eye(4))                    # a loop in bad input ends, it does not hang
    assert tree.lookup("base_link", "a") is None
    with pytest.raises(ValueError, match="must be"):
        tree.add("base_link", "x", np.eye(3))
