"""The carried box: wall thickness from its mass, inertia against the thin-shell formula."""

import numpy as np
import pytest

from models.box import BoxSpec, grasp_positions, grasp_rotations


def test_paper_box_is_hollow_with_a_few_millimetre_wall():
    box = BoxSpec()
    assert 0.004 < box.wall < 0.006
    a, b = box.side, box.side - 2 * box.wall
    assert box.density * (a**3 - b**3) == pytest.approx(box.mass, rel=1e-9)


def test_inertia_approaches_the_thin_shell_value():
    # six thin plates of side s: I = 5/18 m s^2 about each axis, s the mid-wall side
    box = BoxSpec()
    thin = 5.0 / 18.0 * box.mass * (box.side - box.wall) ** 2
    assert box.inertia[0] == pytest.approx(thin, rel=0.01)
    thinner = BoxSpec(mass=0.05)
    assert thinner.inertia[0] == pytest.approx(5.0 / 18.0 * 0.05 * (0.13 - thinner.wall) ** 2, rel=1e-3)


def test_grasp_frames_face_each_other_and_point_inward():
    box = BoxSpec()
    for rot, pos in zip(grasp_rotations(), grasp_positions(box)):
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-15)
        assert np.linalg.det(rot) == pytest.approx(1.0)
        assert rot[:, 2] @ (-pos) > 0  # z points from the face toward the centre
        assert np.linalg.norm(pos) == pytest.approx(box.half)
