"""Fixtures several tests share: a seeded generator, the rectangle task and its cell, local endpoints on free ports."""

from __future__ import annotations

import numpy as np
import pytest

from models.cell import Cell, CellConfig
from service.cooperation.task import TaskConfig, builtin_task


@pytest.fixture
def rng() -> np.random.Generator:
    """A generator seeded 3, fresh per test: the same draws every run."""
    return np.random.default_rng(3)


@pytest.fixture
def rectangle_task() -> TaskConfig:
    """The built-in rectangle task."""
    return builtin_task("rectangle")


@pytest.fixture
def rectangle_cell(rectangle_task: TaskConfig) -> Cell:
    """The cell of the rectangle task: its grasp and its wall."""
    return Cell(CellConfig(grasp=rectangle_task.grasp, wall=rectangle_task.wall))


@pytest.fixture
def tcp_endpoints():
    """tcp_endpoints(n): n endpoints tcp/127.0.0.1:<port> on ports free when asked."""
    from clients.runs.distributed import free_ports

    def endpoints(n: int) -> list[str]:
        return [f"tcp/127.0.0.1:{p}" for p in free_ports(n)]

    return endpoints
