"""What a distributed run's processes leave in its folder, read back: the service's and the plant's rows joined
by tick into the in-process runner's log, and what is missing (a process killed, a record cut short).

Each process writes as it goes: service.mcap and plant.mcap a row a tick (service/recording/row_file.py), and
each its JSON report (service.json, plant.json, robot-ARM.json) once a second and at a clean exit ("final").
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from clients.plant.plant import truth_columns
from clients.runs.result import RunResult, derive_truth
from models.cell import Cell, CellConfig
from models.errors import TandemError
from service.cooperation.task import TaskConfig
from service.coordination.coordinator import CycleRecord
from service.recording.row_file import RecordError, RowRecord, read_rows


class RecordsError(TandemError):
    """A run folder whose records cannot make a run log (no service or plant rows at all)."""


@dataclass
class Survey:
    """Which of the processes' files are there and whole: `missing` says, one line each, what is not."""

    reports: dict[str, dict] = field(default_factory=dict)  # role -> its JSON report, where readable
    rows: dict[str, RowRecord] = field(default_factory=dict)  # "service", "plant" -> their rows, where readable
    missing: list[str] = field(default_factory=list)


def report_name(role: str) -> str:
    """The JSON report's file name of `role` (service, plant, robot/ARM)."""
    return role.replace("/", "-") + ".json"


def survey(folder: Path, arms: list[str]) -> Survey:
    """Read every process's report and rows in `folder`, noting each one missing, unreadable or cut short."""
    found = Survey()
    for role in ("service", "plant", *(f"robot/{a}" for a in arms)):
        path = folder / report_name(role)
        try:
            report = json.loads(path.read_text())
        except FileNotFoundError:
            found.missing.append(f"{role}: no report ({path.name})")
            continue
        except (OSError, ValueError) as bad:
            found.missing.append(f"{role}: its report {path.name} is unreadable ({bad})")
            continue
        found.reports[role] = report
        if not report.get("final"):
            found.missing.append(f"{role}: its report is the last one it wrote while running (at tick "
                                 f"{report.get('tick')}): the process did not end cleanly")
    for role in ("service", "plant"):
        path = folder / f"{role}.mcap"
        try:
            rows = found.rows[role] = read_rows(path)
        except RecordError as bad:
            found.missing.append(f"{role}: no rows ({bad})")
            continue
        if not rows.complete:
            last = int(rows.columns["tick"][-1]) if rows.rows else None
            found.missing.append(f"{role}: its rows end at tick {last} ({rows.rows} rows; {rows.ended})")
    return found


def plant_truth(rows: RowRecord, n: int, dof: int) -> dict[str, np.ndarray]:
    """The plant's rows as the log's true columns (clients/plant/plant.py truth_columns), with their ticks."""
    c = rows.columns
    flat = np.concatenate([c["truth_state"], c["torques"].reshape(rows.rows, -1)], axis=1)
    return {"tick": c["tick"].astype(int), **truth_columns(flat, n, dof)}


def merge_records(folder: Path, task: TaskConfig) -> RunResult:
    """The run log from what the processes recorded: the service's rows joined with the plant's of the same
    tick. A tick one of them lacks is left out and said in the result's `missing`, as is every file that is not
    there or not whole; RecordsError if there is nothing to join."""
    cell = Cell(CellConfig(grasp=task.grasp, wall=task.wall))
    arms = [s.name for s in cell.specs]
    found = survey(folder, arms)
    if "service" not in found.rows or "plant" not in found.rows:
        raise RecordsError(f"no run log can be made from {folder}: " + "; ".join(found.missing))
    service = found.rows["service"].columns
    plant = plant_truth(found.rows["plant"], len(arms), cell.specs[0].dof)
    index = {int(t): i for i, t in enumerate(plant["tick"])}
    ticks = service["tick"].astype(int)
    kept = np.array([int(t) in index for t in ticks], dtype=bool)
    if not kept.all():
        lacking = ticks[~kept]
        found.missing.append(f"plant: no row for {lacking.size} ticks the service cycled ({lacking[0]} to "
                             f"{lacking[-1]}): left out of the log")
    rows = np.array([index[int(t)] for t in ticks[kept]], dtype=int)
    log = CycleRecord.log_from_rows({name: values[kept] for name, values in service.items()})
    log["t"] = service["t"][kept]
    for name, values in plant.items():
        if name != "tick":
            log[name] = values[rows]
    info = found.reports.get("service", {})
    saturated = [int(found.reports.get(f"robot/{a}", {}).get("torque_saturated_cycles", 0)) for a in arms]
    return RunResult(task=task, log=derive_truth(log, cell), cycles=int(info.get("cycles", int(kept.sum()))),
                     qp_solves=info.get("qp_solves", 0), qp_failures=info.get("qp_failures", 0),
                     qp_fallbacks=info.get("qp_fallbacks", 0), qp_fast=info.get("qp_fast", 0),
                     stop_reason=info.get("stop_reason"), saturated_cycles=saturated, missing=found.missing)
