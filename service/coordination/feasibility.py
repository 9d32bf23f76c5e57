"""Whether a task can be held at all by the cell's arms, checked when it is loaded: a squeeze or a load that no
grasp wrench within the arms' capacity boxes and the pads' friction can give is refused, with what binds and
by how much (ConfigError). The joint-torque limits depend on the arms' posture and are the QP's, cycle by
cycle."""

from __future__ import annotations

import numpy as np

from models.arms import GRAVITY
from models.errors import ConfigError
from service.coordination.friction import FrictionSpec
from service.coordination.planner import Move, PathPlanner

ACCELERATION_SAMPLES = 4000
"""Samples of the path for its peak acceleration."""


def peak_acceleration(moves: list[Move], samples: int = ACCELERATION_SAMPLES) -> float:
    """[m/s^2] the path reference's largest acceleration, sampled."""
    planner = PathPlanner(np.zeros(3), moves, np.eye(3), 1.0)
    times = np.linspace(0.0, planner.duration, samples)
    return float(max((np.linalg.norm(planner.reference(t).acceleration) for t in times), default=0.0))


def check_feasible(squeeze: float, mass: float, grasp_points: np.ndarray, capacities_kg: list[float],
                   names: list[str], moves: list[Move], friction: FrictionSpec | None) -> None:
    """ConfigError if the squeeze [N] of the grasps at `grasp_points` (N x 3, box frame or world) cannot be
    pushed within each arm's capacity box (its rated payload's weight per force axis), if the box of `mass`
    [kg] moving along `moves` weighs more than the arms can carry, or, for pads (`friction`, its planning mu),
    if the squeeze cannot hold the box by friction."""
    capacity = np.asarray(capacities_kg, dtype=float) * GRAVITY
    for k in range(len(grasp_points) - 1):
        line = grasp_points[k + 1] - grasp_points[k]
        line = line / np.linalg.norm(line)
        for i in (k, k + 1):  # the most the arm's box lets it push along the grasp line
            reach = capacity[i] * float(np.abs(line).sum())
            if squeeze > reach:
                raise ConfigError(
                    f"internal_force {squeeze:g} N: the {names[i]} can push {reach:.2f} N along the grasp line "
                    f"(its capacity, {capacities_kg[i]:g} kg x g per axis), {squeeze - reach:.2f} N too little")
    accel = peak_acceleration(moves)
    load = mass * (GRAVITY + accel)
    if load > capacity.sum():
        raise ConfigError(f"the box needs up to {load:.2f} N ({mass:g} kg at up to {accel:.2f} m/s^2 besides g): "
                          f"the arms carry {capacity.sum():.2f} N together")
    if friction is None:
        return
    if squeeze < friction.min_normal:
        raise ConfigError(f"internal_force {squeeze:g} N: the pads need at least {friction.min_normal:g} N of "
                          "normal force each")
    slope = friction.mu / np.sqrt(2.0)  # the distributor's pyramid: per tangent axis
    held = len(grasp_points) * slope * squeeze
    if load > held:
        raise ConfigError(
            f"internal_force {squeeze:g} N: the pads hold {held:.2f} N by friction (mu {friction.mu:.3g} planned, "
            f"{slope:.3g} per tangent axis), the box needs {load:.2f} N ({mass:g} kg at up to {accel:.2f} m/s^2 "
            f"besides g): at least {load / (len(grasp_points) * slope):.2f} N")
