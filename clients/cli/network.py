"""`tandem plant|robot|serve|router|status|task|config|monitor`: the cell's processes and their operator verbs.

Every verb takes --cell (the name under tandem/<cell>/), --listen and
--connect (Zenoh locators, repeatable) and --multicast (scouting; by default
on only when no endpoint is given, so that processes on one machine find
each other with no arguments).
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.live import Live
from rich.markup import escape
from rich.table import Table

from clients.cli.common import fail, task_config
from service.cooperation.clock import Clock

console = Console()

Cell = Annotated[str, typer.Option(help="the cell's name: keys live under tandem/<cell>/")]
Listen = Annotated[list[str] | None, typer.Option(help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 "
                                                       "(repeat)")]
Connect = Annotated[list[str] | None, typer.Option(help="Zenoh endpoint to connect to (repeat)")]
Multicast = Annotated[bool | None, typer.Option(help="Zenoh multicast scouting (default: on when no endpoint "
                                                     "is given)")]
LowLatency = Annotated[bool, typer.Option(help="Zenoh's low-latency transport; every process of the cell must "
                                               "agree (run --distributed sets it)")]
Gossip = Annotated[bool, typer.Option(help="Zenoh's gossip: learn of peers from peers and link to them (off: only "
                                           "the endpoints named)")]
TaskOpt = Annotated[str, typer.Option("--task", help="rectangle, wall, frictional, or a task file")]
Record = Annotated[Path | None, typer.Option(help="folder to write this process's record to at exit")]


def endpoints(listen, connect, multicast, mode: str = "peer", lowlatency: bool = False, gossip: bool = True):
    from models.errors import ConfigError
    from service.network.transport import Endpoints, zenoh_config

    listen, connect = tuple(listen or ()), tuple(connect or ())
    e = Endpoints(listen, connect, multicast if multicast is not None else not (listen or connect), mode, lowlatency,
                  gossip)
    try:
        zenoh_config(e)
    except ConfigError as err:
        fail(str(err))
    return e


def rt_priority_option(what: str):
    """The --rt-priority option's type, its help naming what runs under SCHED_FIFO."""
    return Annotated[int | None, typer.Option(
        "--rt-priority", help=f"SCHED_FIFO priority 1-99 of {what} (needs CAP_SYS_NICE); default: ordinary",
        min=1, max=99)]


RtPriority = rt_priority_option("the process and its threads")


def _run_process(main, config) -> None:
    from models.errors import TandemError

    try:
        code = main(config)
    except TandemError as err:
        fail(str(err))
    raise typer.Exit(code=code)


def plant_cmd(
    task: TaskOpt = "rectangle", cell: Cell = "cell", listen: Listen = None, connect: Connect = None,
    multicast: Multicast = None, lowlatency: LowLatency = False, gossip: Gossip = True,
    clock: Annotated[Clock, typer.Option(help="lockstep or pipelined (the plant is the clock; the same for the "
                                              "plant) or realtime (1 kHz wall clock)")]
    = Clock.LOCKSTEP,
    noise: Annotated[bool, typer.Option(help="sensor noise, bias and quantization")] = True,
    mismatch: Annotated[bool, typer.Option(help="plant differs from the controllers' models")] = True,
    seed: Annotated[int, typer.Option(help="seed of the sensors' noise", min=0)] = 0,
    deadline: Annotated[float, typer.Option(help="lockstep, pipelined: [s] to wait for an arm's torques (a miss "
                                                 "after)",
                                            min=0.001, max=60.0)] = 2.0,
    startup_timeout: Annotated[float, typer.Option(help="[s] to wait for the other processes", min=0.1)] = 60.0,
    max_seconds: Annotated[float, typer.Option(help="[s] of simulated time, then exit", min=0.001)] = 600.0,
    record: Record = None, rt_priority: RtPriority = None,
) -> None:
    """The simulated cell (MuJoCo): sensor frames out, torques in."""
    from clients.plant.node import PlantNodeConfig, main

    _run_process(main, PlantNodeConfig(
        task=task_config(task), cell=cell,
        endpoints=endpoints(listen, connect, multicast, lowlatency=lowlatency, gossip=gossip), clock=clock, noise=noise,
        mismatch=mismatch, seed=seed, deadline=deadline, startup_timeout=startup_timeout, record=record,
        max_seconds=max_seconds, rt_priority=rt_priority))


def robot_cmd(
    arm: Annotated[str, typer.Argument(help="the arm: sv3x or up6")],
    task: TaskOpt = "rectangle", cell: Cell = "cell", listen: Listen = None, connect: Connect = None,
    multicast: Multicast = None, lowlatency: LowLatency = False, gossip: Gossip = True,
    hold_after: Annotated[float, typer.Option(help="[s] without a setpoint before the safe hold",
                                              min=0.002, max=60.0)] = 1.0,
    clock: Annotated[Clock, typer.Option(help="lockstep (answer each setpoint), pipelined (answer frame k "
                                              "with setpoint k - 1) or realtime (answer each frame with the "
                                              "newest setpoint)")] = Clock.LOCKSTEP,
    record: Record = None, rt_priority: RtPriority = None,
) -> None:
    """One arm's controller (eqs. 14-15): sensor frames and setpoints in, arm state and torques out."""
    from clients.robot.node import RobotNodeConfig, main

    config = task_config(task)
    names = ("sv3x", "up6")
    if arm not in names:
        fail(f"arm must be one of {', '.join(names)}, got {arm!r}")
    cell_endpoints = endpoints(listen, connect, multicast, lowlatency=lowlatency, gossip=gossip)
    _run_process(main, RobotNodeConfig(task=config, arm=arm, cell=cell, endpoints=cell_endpoints,
                                       hold_after=hold_after,
                                       record=record, clock=clock, rt_priority=rt_priority))


def serve_cmd(
    task: TaskOpt = "rectangle", cell: Cell = "cell", listen: Listen = None, connect: Connect = None,
    multicast: Multicast = None, lowlatency: LowLatency = False, gossip: Gossip = True,
    autostart: Annotated[bool, typer.Option(help="start the task at once (else: tandem task start)")] = False,
    record: Record = None,
    clock: Annotated[Clock, typer.Option(help="lockstep, or pipelined or realtime (the robots apply setpoints "
                                              "a tick late or more: the internal-force gain is lowered to "
                                              "tolerate it)")]
    = Clock.LOCKSTEP,
) -> None:
    """The coordination service: arm states in, setpoints out; status, config and command queries."""
    from service.network.node import ServeConfig, main

    cell_endpoints = endpoints(listen, connect, multicast, lowlatency=lowlatency, gossip=gossip)
    _run_process(main, ServeConfig(task=task_config(task), cell=cell, endpoints=cell_endpoints,
                                   autostart=autostart, record=record, clock=clock))


def router_cmd(
    listen: Listen = None, connect: Connect = None, multicast: Multicast = None, lowlatency: LowLatency = False,
) -> None:
    """A Zenoh router, for processes on several machines (clients and peers connect to it)."""
    from service.network.transport import run_router

    e = endpoints(listen or ["tcp/0.0.0.0:7447"], connect, multicast if multicast is not None else False,
                  mode="router", lowlatency=lowlatency)
    console.print(f"zenoh router listening on {', '.join(e.listen)}; Ctrl-C stops it")
    raise typer.Exit(code=run_router(e))


def status_cmd(
    cell: Cell = "cell", connect: Connect = None, multicast: Multicast = None, lowlatency: LowLatency = False,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    timeout: Annotated[float, typer.Option(help="[s] to wait for answers", min=0.05, max=60.0)] = 5.0,
) -> None:
    """What every process of the cell says of itself: task state, phase, errors, counters, rates."""
    wiring = _verb_endpoints(connect, multicast, lowlatency)
    answers = _ask(cell, wiring, "**", "status", None, timeout)
    if not answers:
        fail(f"no process of cell {cell!r} answered within {timeout:g} s")
    if as_json:
        print(json.dumps({"cell": cell, "processes": answers}))
        return
    now = time.monotonic()
    console.print(_status_table(cell, {a.get("role", "?"): (a, now) for a in answers}, now))


def task_cmd(
    command: Annotated[str, typer.Argument(help="start, pause, resume or stop")],
    cell: Cell = "cell", connect: Connect = None, multicast: Multicast = None, lowlatency: LowLatency = False,
    timeout: Annotated[float, typer.Option(help="[s] to wait for the service", min=0.05, max=60.0)] = 5.0,
) -> None:
    """Start, pause (slow to a stop on the path), resume or stop (safe hold) the cell's task."""
    if command not in ("start", "pause", "resume", "stop"):
        fail(f"task command must be start, pause, resume or stop, got {command!r}")
    wiring = _verb_endpoints(connect, multicast, lowlatency)
    answer = _ask_service(cell, wiring, "command", {"command": command}, timeout)
    console.print(f"task {command}: the task is now {answer['state']}")


def config_cmd(
    changes: Annotated[list[str] | None, typer.Argument(help="FIELD=VALUE to change, e.g. priority=weighted "
                                                             "gains.internal_ki=400")] = None,
    cell: Cell = "cell", connect: Connect = None, multicast: Multicast = None, lowlatency: LowLatency = False,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    timeout: Annotated[float, typer.Option(help="[s] to wait for the service", min=0.05, max=60.0)] = 5.0,
) -> None:
    """Read the service's changeable settings, or change some (validated; applied at a cycle boundary)."""
    request = _parse_changes(changes or [])
    wiring = _verb_endpoints(connect, multicast, lowlatency)
    answer = _ask_service(cell, wiring, "config", request or None, timeout)
    if as_json:
        print(json.dumps(answer))
        return
    for name, value in answer["settings"].items():
        console.print(f"{name} = {json.dumps(value)}")
    if request:
        console.print(f"applied at cycle {answer['applied_at_cycle']}")


def monitor_cmd(
    cell: Cell = "cell", connect: Connect = None, multicast: Multicast = None, lowlatency: LowLatency = False,
    rate: Annotated[float, typer.Option(help="[Hz] refresh rate", min=0.2, max=20.0)] = 2.0,
    seconds: Annotated[float | None, typer.Option(help="stop after this long [s] (default: Ctrl-C)",
                                                  min=0.1)] = None,
) -> None:
    """A live table of the cell's processes: rates, errors, forces, counters."""
    from service.network.transport import TransportError, open_session, query, wait_for_links

    e = _verb_endpoints(connect, multicast, lowlatency)
    end = time.monotonic() + seconds if seconds else float("inf")
    if seconds:
        _dump_stacks_if_stuck(seconds + 2.0 + CLOSE_WAIT + 20.0)
    try:
        session = open_session(e)
    except TransportError as err:
        fail(str(err))
    with session, Live(console=console, refresh_per_second=rate) as live:
        wait_for_links(session, e.links(), 2.0)
        try:
            known: dict[str, tuple[dict, float]] = {}  # role -> (its newest answer, when it came)
            while time.monotonic() < end:
                answers = query(session, f"tandem/{cell}/**/query/status", timeout=min(1.0, 1.0 / rate),
                                bounded=True)
                now = time.monotonic()
                known.update({a.get("role", "?"): (a, now) for a in answers})
                live.update(_status_table(cell, known, now))
                time.sleep(1.0 / rate)
        except KeyboardInterrupt:
            pass
        exit_if_stuck(CLOSE_WAIT, "monitor")  # the table is out; closing the session must not hang us


def register(app: typer.Typer) -> None:
    """Add the network verbs to the `tandem` app, in the order --help lists them."""
    app.command("plant")(plant_cmd)
    app.command("robot")(robot_cmd)
    app.command("serve")(serve_cmd)
    app.command("router")(router_cmd)
    app.command("status")(status_cmd)
    app.command("task")(task_cmd)
    app.command("config")(config_cmd)
    app.command("monitor")(monitor_cmd)


CLOSE_WAIT = 5.0
"""[s] a verb that has printed its answer waits this long for its Zenoh session to close, then exits anyway."""


def _watchdog(limit: float, message: str, code: int) -> None:
    """If the process is still alive `limit` [s] from now: the message and every thread's stack to stderr,
    then exit with `code`. A CI run once saw a verb silent for a minute; this says where the next one is."""
    import faulthandler
    import os

    def watch() -> None:
        time.sleep(limit)
        sys.stderr.write(message + " (stacks follow)\n")
        faulthandler.dump_traceback(file=sys.stderr)
        sys.stderr.flush()
        sys.stdout.flush()
        os._exit(code)

    threading.Thread(target=watch, daemon=True).start()


def exit_if_stuck(limit: float, verb: str) -> None:
    """For a verb whose output is complete: its session gets `limit` [s] to close, then it exits 0."""
    _watchdog(limit, f"{verb}: the Zenoh session did not close within {limit:g} s; exiting", 0)


def _dump_stacks_if_stuck(limit: float) -> None:
    """A verb still running after `limit` [s] is stuck where no timeout of ours reaches: it exits 1."""
    _watchdog(limit, f"still running after {limit:g} s, past every timeout of its own", 1)


def _parse_changes(words: list[str]) -> dict:
    """FIELD=VALUE words as a nested dict (values as JSON when they parse, else strings)."""
    out: dict = {}
    for word in words:
        name, sep, value = word.partition("=")
        if not sep or not name:
            fail(f"a change must read FIELD=VALUE, got {word!r}")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        parts = name.split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = parsed
    return out


LINK_WAIT = 5.0
"""[s] an operator verb waits for its session's links (and for the queryable it asks) before asking."""


def _verb_mode(connect) -> str:
    """An operator verb given endpoints joins as a Zenoh client through one of them, not as a peer of the
    cell's mesh: a peer joining a busy mesh can deadlock inside Zenoh 1.10 (seen here: a verb stuck in
    Face::send_interest on a contended lock, about one in thirty; upstream eclipse-zenoh/zenoh#2637);
    as a client, none in 60 runs. Without endpoints it scouts as a peer."""
    return "client" if connect else "peer"


def _verb_endpoints(connect, multicast, lowlatency: bool):
    """An operator verb's endpoints: it listens on none, and joins as _verb_mode says."""
    return endpoints(None, connect, multicast, mode=_verb_mode(connect), lowlatency=lowlatency)


def _ask(cell, wiring, role, name, payload, timeout) -> list[dict]:
    from service.network.transport import (
        TransportError,
        alive_roles,
        open_session,
        query,
        wait_for_links,
        wait_for_queryable,
    )

    key = f"tandem/{cell}/{role}/query/{name}"
    _dump_stacks_if_stuck(2 * LINK_WAIT + timeout + CLOSE_WAIT + 10.0)
    try:
        with open_session(wiring) as session:
            wait_for_links(session, wiring.links(), LINK_WAIT)
            if "*" not in role:  # one process asked: send once it is reachable, never twice
                wait_for_queryable(session, key, LINK_WAIT)
                return query(session, key, payload, timeout)
            # every process asked (status, a read): wait for each live one's queryable, ask all at once, then
            # ask again, one by one, those whose answer did not come (CI saw one answer missing under load)
            alive = alive_roles(session, cell)
            for one in alive:
                wait_for_queryable(session, f"tandem/{cell}/{one}/query/{name}", LINK_WAIT)
            answers = query(session, key, payload, timeout)
            answered = {a.get("role") for a in answers}
            for one in alive:
                if one not in answered:
                    answers += query(session, f"tandem/{cell}/{one}/query/{name}", payload, timeout)
            return answers
    except TransportError as err:
        fail(str(err))


def _ask_service(cell, wiring, name, payload, timeout) -> dict:
    answers = _ask(cell, wiring, "service", name, payload, timeout)
    if not answers:
        fail(f"no service of cell {cell!r} answered within {timeout:g} s")
    answer = answers[0]
    if "error" in answer:
        fail(answer["error"])
    return answer


def _status_table(cell: str, known: dict[str, tuple[dict, float]], now: float) -> Table:
    """One row per process seen so far, from its newest answer; a process silent this refresh says since when."""
    table = Table(title=f"cell {cell}")
    for col in ("process", "pid", "state / phase", "rate [1/s]", "errors", "forces [N] / counters"):
        table.add_column(escape(col))
    for name in sorted(known):
        a, seen = known[name]
        role = name if seen >= now else f"{name} (silent {now - seen:.1f} s)"
        if "error" in a:
            table.add_row(role, "", "error", "", escape(a["error"]), "")
        elif role == "service":
            qp, f = a["qp"], a.get("forces")
            forces = (f"squeeze {f['squeeze_measured']:.2f} (wants {f['squeeze_desired']:.2f}), "
                      f"F_e est z {f['env_estimate'][2]:.2f}; " if f else "")
            table.add_row(role, str(a["pid"]), f"{a['state']} / {a['phase']} ({a['task_time_s']:.2f} s)",
                          f"{a['loop']['cycles_per_s']:.0f}", escape(a["stop_reason"] or "-"),
                          f"{forces}QP {qp['solves']} solves, {qp['failures']} failures, {qp['fallbacks']} "
                          f"fallbacks; priority {a['active_priority']}")
        elif role == "plant":
            table.add_row(role, str(a["pid"]), f"{a['clock']} t = {a['sim_time_s']:.2f} s",
                          f"{a['loop']['cycles_per_s']:.0f}", f"misses {a['misses']} late {a['late']}",
                          f"torque latency p99 {a['torque_latency_us']['p99']:.0f} us")
        else:
            table.add_row(role, str(a["pid"]), "safe hold" if a["safe_hold"] else "following",
                          f"{a['loop']['cycles_per_s']:.0f}", escape(a["hold_reason"] or "-"),
                          f"late setpoints {a['late_setpoints']}, saturated {a['torque_saturated_cycles']}")
    return table
