"""The model checks: what `tandem models check` prints and the model tests assert.

Each check measures one property of the models (compilation, agreement between
MuJoCo, Pinocchio and the DH tables, Jacobians, holding still, statics,
frictional grasp) and returns a CheckResult with the measured value beside its
limit, so the command line and the tests read the same numbers.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from clients.plant.plant import Plant, PlantConfig
from clients.plant.sensors import SensorConfig
from clients.robot.arm_model import cell_arm_models
from clients.robot.gravity_hold import GravityHold, run_hold
from models.arms import ARMS, GRAVITY
from models.cell import Cell, CellConfig, WallConfig
from models.dh import forward_kinematics, geometric_jacobian
from models.ik import pose_error
from models.mjcf import arm_mjcf
from models.workspace import rectangle_report


@dataclass(frozen=True)
class CheckResult:
    """One check: the measured `value` against `limit` (value <= limit passes unless noted in `rule`)."""

    name: str
    value: float
    limit: float
    unit: str
    passed: bool
    detail: str = ""

    def as_dict(self) -> dict:
        return asdict(self)


def _at_most(name: str, value: float, limit: float, unit: str, detail: str = "") -> CheckResult:
    return CheckResult(name, float(value), float(limit), unit, bool(value <= limit), detail)


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    """Largest entry-wise difference relative to the size of b (at least 1)."""
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def model_documents() -> dict[str, str]:
    """Every MJCF tandem generates: each arm alone, and the cell in each grasp and with the wall."""
    docs = {f"arm {name}": arm_mjcf(spec) for name, spec in ARMS.items()}
    base = PlantConfig()
    for label, cell in {
        "cell rigid": CellConfig(),
        "cell frictional": CellConfig(grasp="frictional"),
        "cell wall": CellConfig(wall=WallConfig()),
    }.items():
        docs[label] = Cell(cell).mjcf(base.physics_timestep)
    return docs


def check_compile_and_step(seed: int = 0, duration: float = 1.0) -> list[CheckResult]:
    """Every MJCF compiles and steps `duration` [s] under random torques with no MuJoCo warning."""
    rng = np.random.default_rng(seed)
    results = []
    for label, xml in model_documents().items():
        model = mujoco.MjModel.from_xml_string(xml)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
        steps = int(round(duration / model.opt.timestep))
        for i in range(steps):
            if i % 50 == 0:
                data.ctrl[:] = 0.2 * rng.uniform(lo, hi)
            mujoco.mj_step(model, data)
        warnings = int(np.sum(data.warning.number))
        finite = bool(np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel)))
        value = warnings if finite else np.inf
        results.append(_at_most(f"{label}: warnings in {duration:g} s of random torques", value, 0, "count"))
    return results


def check_pinocchio_vs_mujoco(samples: int = 100, seed: int = 1) -> list[CheckResult]:
    """Pinocchio (controller side) against MuJoCo (plant) at random joint states, arm by arm in the cell."""
    plant = Plant(PlantConfig(sensors=SensorConfig.exact()))
    arms = cell_arm_models(plant.cell)
    m, d = plant.model, plant.data
    rng = np.random.default_rng(seed)
    worst = {"pose": 0.0, "jacobian": 0.0, "mass matrix": 0.0, "bias": 0.0}
    jac_p, jac_r = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    full_mass = np.zeros((m.nv, m.nv))
    for _ in range(samples):
        qs = [rng.uniform(a.lower, a.upper) for a in arms]
        dqs = [rng.uniform(-1.0, 1.0, size=a.model.nv) for a in arms]
        for k in range(len(arms)):
            d.qpos[plant.qpos_adr[k]] = qs[k]
            d.qvel[plant.dof_adr[k]] = dqs[k]
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, full_mass)
        for k, arm in enumerate(arms):
            arm.update(qs[k], dqs[k])
            prefix = plant.cell.prefixes[k]
            dofs = plant.dof_adr[k]
            for site, pose in (("grasp", arm.pose), ("flange", arm.flange_pose)):
                sid = m.site(prefix + site).id
                worst["pose"] = max(
                    worst["pose"],
                    _relative(pose[:3, 3], d.site_xpos[sid]),
                    _relative(pose[:3, :3], d.site_xmat[sid].reshape(3, 3)),
                )
            mujoco.mj_jacSite(m, d, jac_p, jac_r, m.site(prefix + "grasp").id)
            worst["jacobian"] = max(worst["jacobian"], _relative(arm.jacobian, np.vstack([jac_p, jac_r])[:, dofs]))
            worst["mass matrix"] = max(worst["mass matrix"], _relative(arm.mass_matrix, full_mass[np.ix_(dofs, dofs)]))
            worst["bias"] = max(worst["bias"], _relative(arm.bias, d.qfrc_bias[dofs]))
    return [
        _at_most(f"Pinocchio vs MuJoCo: {key} ({samples} states)", value, 1e-8, "relative")
        for key, value in worst.items()
    ]


def check_fk_vs_dh(samples: int = 100, seed: int = 2) -> list[CheckResult]:
    """MuJoCo's flange pose in the base frame equals the DH tables at random joint angles."""
    results = []
    rng = np.random.default_rng(seed)
    for name, spec in ARMS.items():
        model = mujoco.MjModel.from_xml_string(arm_mjcf(spec))
        data = mujoco.MjData(model)
        sid = model.site(f"{name}/flange").id
        lift = np.eye(4)
        lift[2, 3] = spec.base_height
        worst = 0.0
        for _ in range(samples):
            q = rng.uniform(spec.lower, spec.upper)
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            expected = lift @ forward_kinematics(spec.dh, q)
            worst = max(
                worst,
                float(np.max(np.abs(data.site_xpos[sid] - expected[:3, 3]))),
                float(np.max(np.abs(data.site_xmat[sid].reshape(3, 3) - expected[:3, :3]))),
            )
        results.append(_at_most(f"{name}: flange pose vs DH table ({samples} angles)", worst, 1e-12, "m or 1"))
    return results


def check_jacobians_fd(samples: int = 20, seed: int = 3, step: float = 1e-6) -> list[CheckResult]:
    """Grasp-frame Jacobians (Pinocchio and DH) against central finite differences of the pose."""
    plant = Plant(PlantConfig(sensors=SensorConfig.exact()))
    rng = np.random.default_rng(seed)
    results = []
    for k, arm in enumerate(cell_arm_models(plant.cell)):
        spec = arm.spec
        worst_pin, worst_dh = 0.0, 0.0
        tool = plant.cell.flange_T_grasp(k)
        for _ in range(samples):
            q = rng.uniform(arm.lower, arm.upper)
            numeric = np.zeros((6, spec.dof))
            for j in range(spec.dof):
                dq = np.zeros(spec.dof)
                dq[j] = step
                arm.update(q + dq, np.zeros(spec.dof))
                plus = arm.pose.copy()
                arm.update(q - dq, np.zeros(spec.dof))
                minus = arm.pose.copy()
                numeric[:, j] = pose_error(plus, minus) / (2.0 * step)
            arm.update(q, np.zeros(spec.dof))
            worst_pin = max(worst_pin, float(np.max(np.abs(arm.jacobian - numeric))))
            rot6 = np.kron(np.eye(2), plant.cell.world_T_frame0(k)[:3, :3])
            worst_dh = max(worst_dh, float(np.max(np.abs(rot6 @ geometric_jacobian(spec.dh, q, tool) - numeric))))
        results.append(_at_most(f"{spec.name}: Pinocchio Jacobian vs finite differences", worst_pin, 1e-6, "m/rad"))
        results.append(_at_most(f"{spec.name}: DH Jacobian vs finite differences", worst_dh, 1e-6, "m/rad"))
    return results


def check_hold(duration: float = 2.0) -> list[CheckResult]:
    """Gravity compensation with the box's weight shared: drift [m] and statics of the sensors."""
    plant = Plant(PlantConfig(sensors=SensorConfig.exact()))
    report = run_hold(plant, GravityHold(plant), duration)
    weight = plant.cell.box.mass * GRAVITY
    return [
        _at_most(f"hold {duration:g} s: box drift", report.box_drift, 1e-4, "m"),
        _at_most(f"hold {duration:g} s: grasp-frame drift", report.grasp_drift, 1e-4, "m"),
        _at_most(
            "statics: sensors' vertical forces vs box weight",
            abs(report.vertical_force_sum - weight) / weight,
            0.01,
            "relative",
            f"sum {report.vertical_force_sum:.3f} N, weight {weight:.3f} N",
        ),
    ]


def frictional_slip(squeeze: float, duration: float, ramp: float = 0.05, settle: float = 0.1) -> float:
    """Drop [m] of the box relative to the claws over `duration` [s] while squeezed with `squeeze` [N].

    Frictional cell, exact sensors. Each arm: gravity compensation with its
    share of the box, a joint-space PD hold of its start posture (gains scaled
    by the mass matrix's diagonal: 30 rad/s, critically damped, so that the
    light wrist joints stay stable at T = 1 ms), and J^T of the squeeze along
    its grasp frame's z (into the box), ramped up over `ramp` [s]. The drop is
    measured after `settle` [s] more, so the contacts' initial compression does
    not count as slip.
    """
    plant = Plant(PlantConfig(cell=CellConfig(grasp="frictional"), sensors=SensorConfig.exact()))
    hold = GravityHold(plant)
    frame = plant.reset()
    q_start = frame.q.copy()
    omega = 30.0
    period = plant.config.control_period
    start_tick = int(round((ramp + settle) / period))
    box_start = claws_start = 0.0
    for tick in range(start_tick + int(round(duration / period))):
        if tick == start_tick:
            box_start = plant.true_state().box_position[2]
            claws_start = float(np.mean([arm.position[2] for arm in hold.arms]))
        tau = hold.torques(frame)
        push = squeeze * min(1.0, tick * period / ramp)
        for k, arm in enumerate(hold.arms):
            tau[k] += arm.torques_for_wrench(np.r_[push * arm.rotation[:, 2], 0.0, 0.0, 0.0])
            tau[k] += np.diag(arm.mass_matrix) * (omega**2 * (q_start[k] - frame.q[k]) - 2.0 * omega * frame.dq[k])
        frame = plant.step(tau)
    claws = float(np.mean([arm.position[2] for arm in hold.arms]))
    return float((claws - claws_start) - (plant.true_state().box_position[2] - box_start))


def required_squeeze(config: CellConfig | None = None) -> float:
    """Normal force [N] per claw at which two friction pads just carry the box: m g / (2 mu)."""
    config = config or CellConfig(grasp="frictional")
    return config.box.mass * GRAVITY / (2.0 * config.pad_friction)


def check_frictional_grasp(duration: float = 0.5) -> list[CheckResult]:
    """Squeezed too little the box slips out of the frictional grasp; squeezed enough it holds."""
    needed = required_squeeze()
    light, firm = 0.4 * needed, 2.0 * needed
    slip_light = frictional_slip(light, duration)
    slip_firm = frictional_slip(firm, duration)
    return [
        CheckResult(
            f"frictional: squeeze {light:.1f} N (0.4 x needed) slips",
            slip_light,
            0.01,
            "m",
            bool(slip_light > 0.01),
            "box drop relative to the claws; must exceed the limit",
        ),
        _at_most(f"frictional: squeeze {firm:.1f} N (2 x needed) holds", slip_firm, 5e-4, "m"),
    ]


def check_wall(depths: tuple[float, ...] = (0.0005, 0.001, 0.002)) -> list[CheckResult]:
    """The wall is a plane of stiffness k_e: the box pressed `depth` [m] into it at rest is pushed back k_e * depth.

    The box is placed at each depth with zero velocity (kinematics only), the
    plant's wall law evaluated, and one control step taken so the contact
    sensor (exact) reports it: within 1 %, as the box starts to move in that step.
    """
    box = CellConfig().box
    centre = CellConfig().box_center
    surface = centre[2] - box.half
    wall = WallConfig(normal=(0.0, 0.0, 1.0), point=(0.0, 0.0, surface), stiffness=5000.0, damping=300.0)
    plant = Plant(PlantConfig(cell=CellConfig(wall=wall), sensors=SensorConfig.exact()))
    worst_law, worst_sensor = 0.0, 0.0
    for depth in depths:
        plant.reset()
        plant.data.qpos[plant.box_qpos_adr + 2] = centre[2] - depth
        plant.data.qvel[:] = 0.0
        mujoco.mj_forward(plant.model, plant.data)
        expected = wall.stiffness * depth
        plant.apply_wall()
        worst_law = max(worst_law, abs(plant.true_state().wall_force - expected) / expected)
        frame = plant.step(np.zeros((plant.n_arms, plant.dof)))
        worst_sensor = max(worst_sensor, abs(frame.contact_force - expected) / expected)
    return [
        _at_most(f"wall: force = k_e x depth at {len(depths)} depths", worst_law, 1e-9, "relative"),
        _at_most("wall: contact sensor (exact) one step later reads k_e x depth", worst_sensor, 0.01, "relative"),
    ]


def check_workspace() -> list[CheckResult]:
    """Along the 200 x 150 mm rectangle: worst conditioning and smallest joint-limit margin per arm."""
    plant_cell = PlantConfig().cell
    results = []
    for arm in rectangle_report(plant_cell).arms:
        results.append(
            _at_most(f"{arm.name}: worst Jacobian condition on the rectangle", arm.worst_condition, 50.0, "1")
        )
        results.append(
            CheckResult(
                f"{arm.name}: smallest joint-limit margin on the rectangle",
                arm.min_margin_deg,
                15.0,
                "deg",
                bool(arm.min_margin_deg >= 15.0),
                f"joint {arm.min_margin_joint}; must be at least the limit",
            )
        )
    return results


ALL_CHECKS = (
    check_compile_and_step,
    check_fk_vs_dh,
    check_pinocchio_vs_mujoco,
    check_jacobians_fd,
    check_hold,
    check_frictional_grasp,
    check_wall,
    check_workspace,
)
