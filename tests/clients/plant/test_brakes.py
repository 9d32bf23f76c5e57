"""The drives' standstill hold: an arm held by its brakes keeps the box where it was."""

import numpy as np
import pytest

from clients.plant.brakes import Brakes
from clients.plant.plant import Plant
from clients.robot.gravity_hold import GravityHold


@pytest.mark.parametrize("held", [[1], [0, 1]])
def test_held_arms_keep_the_box_where_it_was(held):
    """The cell holding the box by gravity compensation; then the drives hold `held` for 2 s: the box moves
    less than 0.1 mm and the held arms' joints less than 1 mrad."""
    plant = Plant()
    brakes, hold = Brakes(plant), GravityHold(plant)
    frame = plant.reset()
    for _ in range(200):
        frame = plant.step(hold.torques(frame))
    box = plant.true_state().box_position.copy()
    q = plant.true_state().q.copy()
    for k in held:
        brakes.engage(k, "test")
    assert brakes.report(["sv3x", "up6"]).keys() == {["sv3x", "up6"][k] for k in held}
    for _ in range(2000):
        torques = hold.torques(frame)
        for k in held:
            torques[k] = brakes.torques(k)
        frame = plant.step(torques)
    state = plant.true_state()
    assert np.linalg.norm(state.box_position - box) < 1e-4
    assert np.abs(state.q[held] - q[held]).max() < 1e-3


def test_engaging_twice_keeps_the_first_hold():
    plant = Plant()
    brakes = Brakes(plant)
    brakes.engage(0, "first")
    plant.step(np.zeros((2, 6)))
    brakes.engage(0, "second")
    assert brakes.engaged[0] == (0, "first")
