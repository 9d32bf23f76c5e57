"""Every generated MJCF compiles and steps under random torques without a MuJoCo warning."""

import mujoco
import numpy as np
import pytest

from clients.checks.models import check_compile_and_step, model_documents
from models.arms import ARMS


def test_every_model_steps_one_second_without_warnings():
    for result in check_compile_and_step(seed=5):
        assert result.passed, result


@pytest.mark.parametrize("label", sorted(model_documents()))
def test_joint_and_torque_limits_are_in_the_model(label):
    model = mujoco.MjModel.from_xml_string(model_documents()[label])
    for spec in ARMS.values():
        for i in range(1, spec.dof + 1):
            try:
                joint = model.joint(f"{spec.name}/j{i}")
            except KeyError:
                continue  # this document holds the other arm only
            np.testing.assert_allclose(model.jnt_range[joint.id], [spec.lower[i - 1], spec.upper[i - 1]])
            motor = model.actuator(f"{spec.name}/motor{i}")
            tau = spec.torque_limits[i - 1]
            np.testing.assert_allclose(model.actuator_ctrlrange[motor.id], [-tau, tau])


def test_torque_limits_cover_the_rated_payload_at_full_reach():
    for spec in ARMS.values():
        # shoulder pitch holds at least the payload at the horizontal reach, twice over
        reach = spec.dh[1].a + spec.dh[2].a + np.hypot(spec.dh[3].a, spec.dh[3].d)
        assert spec.torque_limits[1] > 2 * 9.81 * spec.rated_payload * (reach - spec.dh[1].a)
        assert np.all(spec.torque_limits > 0)


def test_estimated_masses_match_robots_md():
    assert ARMS["up6"].total_mass == pytest.approx(130.0, rel=0.1)
    assert ARMS["sv3x"].total_mass == pytest.approx(30.0, rel=0.1)
