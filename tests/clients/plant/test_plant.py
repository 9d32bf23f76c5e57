"""The plant: timestep checks, refused torques, seeded sensors, holding still, statics, friction, the wall."""

import numpy as np
import pytest
from pydantic import ValidationError

from clients.checks.models import check_frictional_grasp, check_wall
from clients.plant.plant import Plant, PlantConfig
from clients.plant.sensors import SensorConfig
from clients.robot.gravity_hold import GravityHold, run_hold
from models.arms import GRAVITY
from models.errors import ModelError


@pytest.fixture(scope="module")
def exact_plant():
    return Plant(PlantConfig(sensors=SensorConfig.exact()))


def test_timestep_must_divide_the_control_period():
    with pytest.raises(ValidationError, match="physics_timestep 0.0003 s must divide control_period 0.001 s"):
        PlantConfig(physics_timestep=0.0003)
    assert PlantConfig(physics_timestep=0.00025).substeps == 4


@pytest.mark.parametrize("bad", [np.zeros((2, 5)), np.full((2, 6), np.nan), np.full((2, 6), np.inf)])
def test_bad_torques_are_refused_and_nothing_is_stepped(exact_plant, bad):
    exact_plant.reset()
    t0 = exact_plant.time
    with pytest.raises(ModelError):
        exact_plant.step(bad)
    assert exact_plant.time == t0


@pytest.mark.parametrize("sensors, timestep", [(SensorConfig(seed=3), 0.001), (SensorConfig.exact(), 0.001),
                                               (SensorConfig(seed=4), 0.00025)], ids=["noisy", "exact", "4-substeps"])
def test_the_c_step_equals_the_python_step_bit_for_bit(sensors, timestep):
    config = PlantConfig(sensors=sensors, physics_timestep=timestep)
    compiled, python = Plant(config), Plant(config, native=False)
    if not compiled.steps_natively:
        pytest.skip("no C compiler here: the plant steps in Python only")
    assert not python.steps_natively
    hold, rng = GravityHold(python), np.random.default_rng(7)
    a, b = compiled.reset(), python.reset()
    np.testing.assert_array_equal(compiled.truth_state_row(), python.truth_state_row())  # the log's true state
    for _ in range(600):  # more than two noise batches
        tau = hold.torques(b) + rng.normal(0.0, 3.0, (2, 6))
        a, b = compiled.step(tau), python.step(tau)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(compiled.truth_state_row(), python.truth_state_row())
    np.testing.assert_array_equal(compiled.data.qpos, python.data.qpos)


def test_the_c_step_refuses_a_bad_torque_with_nothing_applied():
    plant = Plant(PlantConfig(sensors=SensorConfig(seed=1)))
    reference = Plant(PlantConfig(sensors=SensorConfig(seed=1)), native=False)
    if not plant.steps_natively:
        pytest.skip("no C compiler here: the plant steps in Python only")
    plant.reset(), reference.reset()
    bad = np.zeros((2, 6))
    bad[1, 4] = np.nan
    with pytest.raises(ModelError, match="finite"):
        plant.step(bad)
    assert plant.time == 0.0 and plant.tick == 0
    # nothing consumed either: the next good step reads what the Python plant reads
    np.testing.assert_array_equal(plant.step(np.zeros((2, 6))).wrench_sensor,
                                  reference.step(np.zeros((2, 6))).wrench_sensor)


def test_a_plant_with_a_wall_steps_in_python():
    from models.cell import CellConfig, WallConfig

    assert not Plant(PlantConfig(cell=CellConfig(wall=WallConfig()))).steps_natively


def test_exact_sensors_read_the_true_state(exact_plant):
    frame = exact_plant.reset()
    np.testing.assert_array_equal(frame.q, np.array(exact_plant.cell.q_nominal))
    frame = exact_plant.step(np.zeros((2, 6)))
    np.testing.assert_array_equal(frame.q, exact_plant.data.qpos[:12].reshape(2, 6))
    np.testing.assert_array_equal(frame.wrench_sensor, exact_plant.true_state().wrench_sensor)


def test_sensor_frames_do_not_change_after_they_are_made(exact_plant):
    frame = exact_plant.reset()
    q = frame.q.copy()
    exact_plant.step(np.zeros((2, 6)))
    np.testing.assert_array_equal(frame.q, q)


def _readings(seed, steps=300):
    plant = Plant(PlantConfig(sensors=SensorConfig(seed=seed)))
    hold = GravityHold(plant)
    frame = plant.reset()
    out = []
    for _ in range(steps):
        frame = plant.step(hold.torques(frame))
        out.append(np.concatenate([frame.q.ravel(), frame.dq.ravel(), frame.wrench_sensor.ravel()]))
    return np.array(out)


def test_noise_is_seeded_repeatable_and_quantized():
    a, b, c = _readings(3), _readings(3), _readings(4)
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a - c)) > 1e-3
    step = SensorConfig().encoder_step
    q = a[:, :12]
    np.testing.assert_allclose(q / step, np.rint(q / step), atol=1e-6)
    force_step = SensorConfig().force_step
    forces = a[:, 24:].reshape(-1, 2, 6)[:, :, :3]
    np.testing.assert_allclose(forces / force_step, np.rint(forces / force_step), atol=1e-6)


def test_sensor_noise_has_the_configured_spread():
    config = SensorConfig(seed=9, force_bias=0.0, force_step=0.0, torque_step=0.0)
    plant = Plant(PlantConfig(sensors=config))
    frame = plant.reset()
    forces = []
    for _ in range(2000):
        frame = plant.step(np.zeros((2, 6)))
        forces.append(frame.wrench_sensor[:, 0] - plant.true_state().wrench_sensor[:, 0])
    assert np.std(forces) == pytest.approx(config.force_noise, rel=0.1)


def test_holding_still_drifts_less_than_a_tenth_of_a_millimetre(exact_plant):
    report = run_hold(exact_plant, GravityHold(exact_plant), duration=2.0)
    assert report.box_drift < 1e-4
    assert report.grasp_drift < 1e-4


def test_statics_wrist_sensors_carry_the_box_weight(exact_plant):
    report = run_hold(exact_plant, GravityHold(exact_plant), duration=0.3)
    weight = exact_plant.cell.box.mass * GRAVITY
    assert weight == pytest.approx(12.75, abs=0.01)
    assert report.vertical_force_sum == pytest.approx(weight, rel=0.01)


def test_frictional_grasp_slips_when_squeezed_too_little_and_holds_when_enough():
    light, firm = check_frictional_grasp()
    assert light.passed, light
    assert firm.passed, firm


def test_wall_is_a_spring_of_the_chosen_stiffness():
    for result in check_wall():
        assert result.passed, result


def test_truth_rows_expand_to_the_true_state():
    """The run log's one vector a tick gives back what true_state() says, column by column."""
    plant = Plant(PlantConfig())
    hold, rng = GravityHold(plant), np.random.default_rng(2)
    frame = plant.reset()
    rows, states, torques = [], [], []
    for _ in range(50):
        tau = hold.torques(frame) + rng.normal(0.0, 1.0, (2, 6))
        rows.append(plant.truth_row(tau))
        states.append(plant.true_state())
        torques.append(tau)
        frame = plant.step(tau)
    columns = plant.truth_columns(np.array(rows))
    np.testing.assert_array_equal(columns["true_position"], [s.box_position for s in states])
    np.testing.assert_array_equal(columns["true_rotation"], [s.box_rotation for s in states])
    np.testing.assert_allclose(columns["true_twist"], [s.box_twist for s in states], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(columns["true_q"], [s.q for s in states])
    np.testing.assert_array_equal(columns["wrench_sensor_true"], [s.wrench_sensor for s in states])
    np.testing.assert_array_equal(columns["env_true"], [s.wall_force for s in states])
    np.testing.assert_array_equal(columns["torques"], torques)
