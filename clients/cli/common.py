"""What both halves of the command line share: the one-line refusal, and a task by name or file."""

from __future__ import annotations

import sys

import typer


def fail(message: str) -> None:
    """One line on stderr, exit status 2."""
    print(f"tandem: {message}", file=sys.stderr)
    raise typer.Exit(code=2)


def task_config(name: str):
    """The built-in task `name` (rectangle, wall, frictional), else the task file at `name`; bad ones fail()."""
    from models.errors import ConfigError
    from service.cooperation.task import builtin_task, load_task

    try:
        return builtin_task(name) if name in ("rectangle", "wall", "frictional") else load_task(name)
    except ConfigError as err:
        fail(str(err))
