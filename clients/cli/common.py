"""What both halves of the command line share: the one-line refusal, and a task by name or file."""

from __future__ import annotations

import sys

import typer


def fail(message: str) -> None:
    """One line on stderr, exit status 2."""
    print(f"tandem: {message}", file=sys.stderr)
    raise typer.Exit(code=2)


SAFE_STOP_EXIT = 3
"""Exit status of a run whose task ended in a safe stop (the run folder is written all the same)."""


CELL_FAILED_EXIT = 4
"""Exit status of a distributed run one of whose processes died or did not stop cleanly (the run folder holds
what the processes recorded)."""


def exit_if_stopped(summary: dict) -> None:
    """A run's last word: exit SAFE_STOP_EXIT, with the reason on stderr, when its task ended in a safe stop."""
    reason = summary.get("stop_reason")
    if reason:
        print(f"tandem: the task ended in a safe stop: {reason} (run folder {summary.get('run_dir')})",
              file=sys.stderr)
        raise typer.Exit(code=SAFE_STOP_EXIT)


def task_config(name: str):
    """The built-in task `name` (rectangle, wall, frictional), else the task file at `name`; bad ones, and
    ones the cell cannot hold (CoordinationService.check_task), fail()."""
    from clients.builders import plant_config_for
    from models.cell import Cell
    from models.errors import ConfigError
    from service.cooperation.task import builtin_task, load_task
    from service.coordination.coordinator import CoordinationService

    try:
        task = builtin_task(name) if name in ("rectangle", "wall", "frictional") else load_task(name)
        CoordinationService.check_task(task, Cell(plant_config_for(task).cell))
        return task
    except ConfigError as err:
        fail(str(err))
