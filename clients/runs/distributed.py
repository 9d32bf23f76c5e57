"""`tandem run TASK --distributed`: plant, robot controllers and service as separate processes over Zenoh.

The launcher gives each process its own loopback endpoint and the others'
(a full peer-to-peer mesh, multicast off, no router), starts them in their
own process group, follows the service's status messages until the task is
done, stops the cell in order (service, then the robot controllers, which
hold their arms, then the plant), and merges the processes' records into
the same run log as the in-process runner's.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from clients.runs.records import RecordsError, merge_records
from clients.runs.result import RunResult
from models.cell import Cell, CellConfig
from models.errors import TandemError
from service.cooperation.clock import Clock
from service.cooperation.states import Phase
from service.cooperation.task import TaskConfig, task_for_clock
from service.network.transport import Endpoints, Inbox, open_session
from service.wire.admission import SequenceWindow, Stream
from service.wire.protocol import Decoder, Kind, key

STOP_WAIT = 2.0
"""[s] a process has to exit after SIGTERM before it is killed (and reported)."""


class LaunchError(TandemError):
    """A process of the distributed cell failed to start, died, or did not stop."""


def free_ports(n: int) -> list[int]:
    """n TCP ports free on loopback now."""
    sockets, ports = [], []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        sockets.append(s)
        ports.append(s.getsockname()[1])
    for s in sockets:
        s.close()
    return ports


def _die_with_the_launcher() -> None:
    """In the child, before exec: SIGTERM when the launcher dies (Linux's PR_SET_PDEATHSIG), so that a
    launcher killed outright (a test runner stopped, a SIGKILL) leaves no process of the cell behind."""
    import ctypes

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
    except OSError:
        pass  # not Linux: the launcher's own stop() is then the only guard


def endpoint_args(listen: str, connect: list[str]) -> list[str]:
    args = ["--listen", listen, "--no-multicast"]
    for c in connect:
        args += ["--connect", c]
    return args


@dataclass
class Child:
    role: str
    process: subprocess.Popen
    log: Path


class DistributedCell:
    """The four processes of one run, started, watched and stopped by this launcher (use as a context manager)."""

    def __init__(self, task: TaskConfig, folder: Path, cell: str = "cell", clock: Clock = Clock.LOCKSTEP,
                 noise: bool = True, mismatch: bool = True, seed: int = 0, autostart: bool = True,
                 extra: dict[str, list[str]] | None = None, router: str | None = None, rt_priority: int | None = None):
        """router: a Zenoh router's endpoint that every process connects to instead of the loopback mesh;
        rt_priority: SCHED_FIFO priority of the plant and the robot controllers (the service stays ordinary:
        in real time its rate may give, the arms' may not)."""
        self.task = task
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.cell = cell
        self.clock = Clock(clock)
        self.arms = [s.name for s in Cell(CellConfig(grasp=task.grasp, wall=task.wall)).specs]
        roles = ["plant", *(f"robot/{a}" for a in self.arms), "service"]
        ports = free_ports(len(roles) + 1)
        self.endpoints = {r: f"tcp/127.0.0.1:{p}" for r, p in zip(roles, ports)}
        self.own_endpoint = f"tcp/127.0.0.1:{ports[-1]}"
        task_file = self.folder / "task.json"
        task_file.write_text(task.model_dump_json())
        common = ["--task", str(task_file), "--cell", cell, "--record", str(self.folder), "--clock", self.clock.value]
        args = {
            "plant": ["plant", *common, "--seed", str(seed),
                      *([] if noise else ["--no-noise"]), *([] if mismatch else ["--no-mismatch"])],
            "service": ["serve", *common, *(["--autostart"] if autostart else [])],
            **{f"robot/{a}": ["robot", a, *common,
                              "--hold-after", "0.1" if self.clock == Clock.REALTIME else "1.0"] for a in self.arms},
        }
        if rt_priority is not None:
            for role in ("plant", *(f"robot/{a}" for a in self.arms)):
                args[role] += ["--rt-priority", str(rt_priority)]
        for role, more in (extra or {}).items():
            args[role] = args[role] + more
        self.router = router
        self.connects = {r: [self.endpoints[o] for o in roles if o != r] for r in roles}  # the full mesh
        self.gossip = True
        self._verbs = args
        self.args: dict[str, list[str]] = {}
        self._build_args()
        self.children: dict[str, Child] = {}

    def _build_args(self) -> None:
        def wiring(role: str) -> list[str]:
            if self.router is not None:
                return ["--connect", self.router, "--no-multicast"]
            # the mesh is ours alone: Zenoh's low-latency transport on every link
            return [*endpoint_args(self.endpoints[role], self.connects[role]), "--lowlatency",
                    *([] if self.gossip else ["--no-gossip"])]

        self.args = {r: [sys.executable, "-m", "clients.cli.main", *a, *wiring(r)] for r, a in self._verbs.items()}

    def route(self, source: str, target: str, through: str) -> None:
        """Before start(): `source` reaches `target` only by the endpoint `through` (a forwarder to target's
        listen endpoint, clients/checks/link_faults.py), `target` does not connect to `source`, and no process
        gossips (with gossip the two learn each other's endpoints from a third and link directly)."""
        if self.children or self.router is not None:
            raise RuntimeError("route() is for a loopback mesh not started yet")
        self.connects[source] = [through if e == self.endpoints[target] else e for e in self.connects[source]]
        self.connects[target] = [e for e in self.connects[target] if e != self.endpoints[source]]
        self.gossip = False
        self._build_args()

    def start(self) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        for role, argv in self.args.items():
            log = self.folder / f"{role.replace('/', '-')}.log"
            with open(log, "w") as f:
                # own process group: a Ctrl-C reaches the launcher only, which stops the cell in order
                process = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, env=env, start_new_session=True,
                                           cwd=Path(__file__).resolve().parents[2], preexec_fn=_die_with_the_launcher)
            self.children[role] = Child(role, process, log)

    def session(self):
        """A Zenoh session of the launcher's own, on the cell's mesh (or through its router)."""
        if self.router is not None:
            return open_session(Endpoints(connect=(self.router,)))
        return open_session(Endpoints(listen=(self.own_endpoint,), connect=tuple(self.endpoints.values()),
                                      lowlatency=True, gossip=self.gossip))

    def dead(self) -> list[str]:
        """Roles whose process has exited."""
        return [r for r, c in self.children.items() if c.process.poll() is not None]

    def tail(self, role: str, lines: int = 8) -> str:
        text = self.children[role].log.read_text(errors="replace").strip().splitlines()
        return "\n".join(text[-lines:])

    def stop(self, order: list[str] | None = None) -> dict[str, int]:
        """SIGTERM in order (service, robot controllers, plant), each given STOP_WAIT; the exit codes.

        A process still running then is killed and its code reported as 'killed' (negative).
        """
        order = order or ["service", *(f"robot/{a}" for a in self.arms), "plant"]
        codes = {}
        for role in order:
            child = self.children.get(role)
            if child is None:
                continue
            p = child.process
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=STOP_WAIT)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
            codes[role] = p.returncode
        return codes

    def __enter__(self) -> DistributedCell:
        self.start()
        return self

    def __exit__(self, *_exc) -> None:
        self.stop()


STATUS_AHEAD = 1 << 24
"""How far the service's status counter may run ahead of the newest status a reader took (the first: of 0).
The counter is no tick: it runs on at least five times a second from the service's start, so a reader that
joins late (a slow start, a monitor) sees a high first number; 2**24 is some 39 days of it."""


class StatusReader(Stream):
    """The service's status messages as a launcher takes them: decoded, and only in sequence (the service's
    status counter: a replay, or a number more than STATUS_AHEAD ahead, is refused and counted in
    `decoder.refused`)."""

    __slots__ = ()

    def __init__(self):
        super().__init__(Decoder(Kind.STATUS), SequenceWindow(ahead=STATUS_AHEAD))


def follow(cell: DistributedCell, session, timeout: float,
           progress: Callable[[float, str], None] | None = None, reader: StatusReader | None = None) -> str:
    """Wait for the service to report the task done; the last phase. LaunchError if a process dies first.
    reader: the StatusReader to read with (its counts are the caller's to see), a new one by default."""
    inbox = Inbox()
    reader = reader if reader is not None else StatusReader()
    sub = session.declare_subscriber(key(cell.cell, Kind.STATUS), inbox.samples("status"))
    try:
        deadline = time.monotonic() + timeout
        phase = Phase.HOLD
        while time.monotonic() < deadline:
            item = inbox.get(timeout=0.2)
            if item is not None:
                msg = reader.read(item[1])
                if msg is not None:
                    phase = msg.values["phase"]
                    if progress is not None:
                        progress(msg.sim_time, phase)
                    if phase == Phase.DONE:
                        return phase
            dead = cell.dead()
            if dead:
                role = dead[0]
                raise LaunchError(f"the {role} process exited (code {cell.children[role].process.returncode}) "
                                  f"before the task was done; its log ends:\n{cell.tail(role)}")
        raise LaunchError(f"the task was not done after {timeout:g} s of wall time (last phase {phase})")
    finally:
        sub.undeclare()


def run_distributed(task: TaskConfig, folder: Path, clock: Clock = Clock.LOCKSTEP, noise: bool = True,
                    mismatch: bool = True, seed: int = 0, timeout: float = 1800.0,
                    progress: Callable[[float, str], None] | None = None,
                    rt_priority: int | None = None) -> tuple[RunResult, dict]:
    """Run `task` on four processes; the merged result and the processes' own reports (exit codes, counters).
    A process that dies, or a task not done within `timeout`, stops the cell: what the processes recorded is
    merged all the same, and report["failure"] says what went wrong (None: nothing), report["missing"] what the
    records lack."""
    cell = DistributedCell(task, folder, clock=clock, noise=noise, mismatch=mismatch, seed=seed,
                           rt_priority=rt_priority)
    started = time.monotonic()
    failure = None
    with cell:
        with cell.session() as session:
            try:
                follow(cell, session, timeout, progress)
            except LaunchError as err:  # a process died or the task hung: the cell is stopped, its records kept
                failure = str(err)
        wall = time.monotonic() - started
        codes = cell.stop()
    bad = {r: c for r, c in codes.items() if c != 0}
    if bad and failure is None:
        failure = f"processes did not stop cleanly: {bad}; see the logs in {folder}"
    ran = task_for_clock(task, clock)[0]  # the gain the service lowered to
    try:
        result = merge_records(folder, ran)
    except RecordsError as err:
        raise LaunchError(f"{failure or 'the run failed'}; and {err}") from err
    plant = json.loads((folder / "plant.json").read_text()) if (folder / "plant.json").exists() else {}
    service = json.loads((folder / "service.json").read_text()) if (folder / "service.json").exists() else {}
    report = {"wall_s": wall, "exit_codes": codes, "plant": plant, "service_loop": service.get("loop", {}),
              "failure": failure, "missing": result.missing}
    return result, report
