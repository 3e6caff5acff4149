"""The MuJoCo model of the hand, pen, paper and touch, built in code with `mujoco.MjSpec`.

World frame: z up, the paper is the plane z = 0, the pen axis starts at x = y = 0.

Hand (Sec. III-A): the arm's wrist is a Cartesian (x, y, z) stage of three slide joints under
stiff position servos (`wrist_x`, `wrist_y`, `wrist_z`); the `hand` body (palm) carries three
fingers. Finger 1 has two flexion joints (`f1_mcp`, `f1_pip`); fingers 2 and 3 also a base
spread joint (`f2_spread`, `f3_spread`, 0 to 90 degrees: 0 puts them side by side opposing
finger 1, the tripod grasp uses `hand.grasp_spread_deg`). Each finger's frame has x pointing
where it closes, z up; its links hang down from the palm and positive flexion swings the
fingertip towards the pen. Every finger joint has a position servo with the calibrated Kp and
joint damping Kd (the paper's K_p^(sim), K_d^(sim), Sec. IV-C.2).

Touch: each fingertip is a sphere (the curved pad) with a 128-vertex shell patch (MuJoCo's
builtin `wedge` mesh) on its surface facing the pen in the grasp; MuJoCo's `tactile` sensor gives
the pen's penetration depth at each vertex (taxel), a `contact` sensor the pad's contact normal
force. `writing_rl.sim.tactile` turns these into taxel forces and signals.

Pen: a free body whose origin is the tip point, axis +z: a thin capsule tip section and a
cylinder. It collides only with the pads and the paper (the links and palm are visual): the
pen's back end may pass the palm, as a real pen rests in the hand's web.

Physics settings, and why:
- `implicitfast`: the servos' damping (Kd 2.63 on links of ~1e-5 kg m^2) and the stiff wrist are
  integrated implicitly; explicit Euler with these gains diverges (DESIGN.md), and MuJoCo then
  silently resets the state (only the warning counters show it).
- timestep 2 ms (`physics.timestep`): 2 physics steps per 250 Hz control cycle, 10 per 50 Hz
  policy step. With 4 ms, MuJoCo's safety clamp (solref time constant >= 2 dt) forces the pad
  contacts to 8 ms or softer; measured on the 12 g pen, the pad forces then fall from 1.15 N to
  0.8 N when the grasp lets go of the pen and the pen slides 0.6 mm, against a steady 1.36 N and
  0.13 mm of creep in 1.8 s at 2 ms (twice the cost per simulated second).
- condim 6 at the pads: torsional friction keeps the pen from spinning about a contact normal,
  and rolling friction (`_PAD_ROLLING`, a ~2 mm lever) stands for the soft pad's contact patch.
  Without it three point contacts at one height let the pen pivot freely in the grasp: a 1 mm
  scripted move of the grasp point swung the tip 6 mm; with it, about 1 mm. Condim 3 at the tip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from writing_rl.errors import ParameterError
from writing_rl.sim.params import (
    FINGER_JOINTS,
    FLEXION_JOINTS,
    SPREAD_JOINTS,
    WRIST_JOINTS,
    HandParams,
    PenParams,
    SimParams,
)

FINGERS = ("f1", "f2", "f3")

# collision bits: the pen (1) collides with pads and paper (2); nothing else collides
_PEN_BITS = dict(contype=1, conaffinity=2)
_TOUCH_BITS = dict(contype=2, conaffinity=1)
_VISUAL_BITS = dict(contype=0, conaffinity=0)


@dataclass(frozen=True)
class FingerGrasp:
    """The nominal tripod grasp of one finger, from `grasp_pose`.

    q_mcp, q_pip: flexion angles (rad) that put the pad sphere in contact with the pen surface.
    drop: vertical distance (m) from the palm down to the pad centre in that pose.
    distal_pitch: q_mcp + q_pip (rad), the distal link's tilt towards the pen.
    """

    q_mcp: float
    q_pip: float
    drop: float
    distal_pitch: float


def grasp_pose(hand: HandParams, pen: PenParams, distal_pitch: float = 0.5) -> FingerGrasp:
    """Flexion angles that touch a vertical pen with the pad, the distal link at `distal_pitch`.

    In the finger frame the pad centre is at x = L1 sin(q1) + L2 sin(q1 + q2),
    z = -(L1 cos(q1) + L2 cos(q1 + q2)); it must sit `pad_radius + pen.radius` from the pen
    axis, which is `base_radius` from the finger base.
    """
    reach = hand.base_radius - hand.pad_radius - pen.radius
    s = (reach - hand.distal_length * math.sin(distal_pitch)) / hand.proximal_length
    if not -1.0 < s < 1.0:
        raise ParameterError(
            f"the fingers cannot reach a pen of radius {pen.radius} m with hand.base_radius = "
            f"{hand.base_radius} m (reach {reach:.4f} m)"
        )
    q1 = math.asin(s)
    drop = hand.proximal_length * math.cos(q1) + hand.distal_length * math.cos(distal_pitch)
    return FingerGrasp(q_mcp=q1, q_pip=distal_pitch - q1, drop=drop, distal_pitch=distal_pitch)


def palm_height(params: SimParams, tip_height: float) -> float:
    """Palm (hand body) height that puts the grasp contacts `pen.grasp_height` above a pen tip
    at `tip_height` (m), in the nominal grasp."""
    g = grasp_pose(params.hand, params.pen)
    return tip_height + params.pen.grasp_height + g.drop


def _quat_from_axes(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    mat = np.column_stack([x, y, z]).astype(np.float64)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat.reshape(-1))
    return quat


def _quat_z(angle: float) -> list[float]:
    return [math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)]


def _add_finger(
    spec: mujoco.MjSpec, palm: mujoco.MjsBody, name: str, params: SimParams, grasp: FingerGrasp
) -> None:
    hand = params.hand
    spread = math.radians(hand.grasp_spread_deg)
    # base placement: finger 1 at azimuth 180 deg closing towards +x; fingers 2, 3 at azimuth
    # +-spread, whose spread joints (axes +z, -z) turn them from -x towards the pen axis
    if name == "f1":
        pos, quat, axis = [-hand.base_radius, 0.0, 0.0], _quat_z(0.0), None
    else:
        sign = 1.0 if name == "f2" else -1.0
        azimuth = sign * spread
        pos = [hand.base_radius * math.cos(azimuth), hand.base_radius * math.sin(azimuth), 0.0]
        quat, axis = _quat_z(math.pi), [0.0, 0.0, sign]
    base = palm.add_body(name=f"{name}_base", pos=pos, quat=quat)
    base.add_geom(
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[hand.link_radius * 1.3, 0.006],
        mass=0.02,
        rgba=[0.3, 0.3, 0.35, 1],
        **_VISUAL_BITS,
    )
    if axis is not None:
        base.add_joint(
            name=f"{name}_spread",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=axis,
            range=[0.0, math.pi / 2],
        )
    link_kw = dict(type=mujoco.mjtGeom.mjGEOM_CAPSULE, rgba=[0.55, 0.55, 0.6, 1], **_VISUAL_BITS)
    proximal = base.add_body(name=f"{name}_proximal")
    proximal.add_joint(
        name=f"{name}_mcp",
        type=mujoco.mjtJoint.mjJNT_HINGE,
        axis=[0, -1, 0],
        range=[-0.5, 1.6],
    )
    proximal.add_geom(
        fromto=[0, 0, 0, 0, 0, -hand.proximal_length],
        size=[hand.link_radius],
        mass=0.025,
        **link_kw,
    )
    distal = proximal.add_body(name=f"{name}_distal", pos=[0, 0, -hand.proximal_length])
    distal.add_joint(
        name=f"{name}_pip", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, -1, 0], range=[-0.3, 1.8]
    )
    distal.add_geom(
        fromto=[0, 0, 0, 0, 0, -hand.distal_length],
        size=[hand.link_radius * 0.9],
        mass=0.015,
        **link_kw,
    )
    centre = np.array([0.0, 0.0, -hand.distal_length])
    distal.add_geom(
        name=f"{name}_pad",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[hand.pad_radius],
        pos=centre,
        mass=0.005,
        rgba=[0.9, 0.6, 0.3, 1],
        condim=_PAD_CONDIM,
        friction=[params.pen.pad_friction, 0.005, _PAD_ROLLING],
        solref=[hand.pad_solref_timeconst, 1.0],
        solimp=list(_PAD_SOLIMP),
        **_TOUCH_BITS,
    )
    # the taxel shell: a wedge faces its mesh -z; point it at the pen in the nominal grasp,
    # where the contact direction in the distal frame is (cos p, 0, -sin p), p = distal_pitch;
    # its 16 columns run along the finger (mesh y), its 8 rows across it (mesh x)
    p = grasp.distal_pitch
    facing = np.array([math.cos(p), 0.0, -math.sin(p)])
    along = np.array([math.sin(p), 0.0, math.cos(p)])
    across = np.cross(along, -facing)
    distal.add_geom(
        name=f"{name}_taxels",
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname=f"{name}_taxel_mesh",
        pos=centre,
        quat=_quat_from_axes(across, along, -facing),
        group=3,
        mass=0.0,
        rgba=[0.2, 0.8, 0.2, 0.3],
        **_VISUAL_BITS,
    )


def make_spec(params: SimParams) -> mujoco.MjSpec:
    """The model as an `MjSpec`, from validated parameters (see the module docstring)."""
    spec = _new_spec(params.physics)
    _add_taxel_meshes(spec, params)
    world = _add_paper(spec, params)
    _add_wrist_and_hand(spec, world, params)
    _add_pen(spec, world, params)
    _add_actuators(spec, params)
    _add_sensors(spec)
    return spec


def _new_spec(physics) -> mujoco.MjSpec:
    """An empty spec with the solver options (implicitfast, elliptic cones)."""
    spec = mujoco.MjSpec()
    spec.modelname = "inhand_writing"
    opt = spec.option
    opt.timestep = physics.timestep
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = physics.impratio
    opt.iterations = physics.iterations
    spec.compiler.degree = False
    return spec


def _add_taxel_meshes(spec: mujoco.MjSpec, params: SimParams) -> None:
    """Each fingertip's 8 x 16 taxel shell: MuJoCo's builtin wedge mesh (128 vertices)."""
    hand, tactile = params.hand, params.tactile
    for name in FINGERS:
        mesh = spec.add_mesh(name=f"{name}_taxel_mesh")
        mesh.make_wedge(
            resolution=[tactile.rows, tactile.cols],
            fov=[tactile.fov_cols_deg, tactile.fov_rows_deg],
            gamma=0.0,
        )
        mesh.scale = [hand.pad_radius + tactile.shell_offset] * 3


def _add_paper(spec: mujoco.MjSpec, params: SimParams):
    """The paper, the plane z = 0, and a light; returns the world body."""
    pen, physics = params.pen, params.physics
    world = spec.worldbody
    world.add_geom(
        name="paper",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[0.3, 0.3, 0.01],
        rgba=[0.95, 0.95, 0.92, 1],
        friction=[pen.tip_friction, 0.005, 0.0001],
        solref=[physics.paper_solref_timeconst, 1.0],
        condim=3,
        contype=2,
        conaffinity=0,
    )
    world.add_light(pos=[0, 0, 1.0], dir=[0, 0, -1])

    return world


STAGE_TRAVEL = 0.15
"""m: how far the wrist stage's x, y and z slides travel each way from the stage's start (the
joints' limits). The paper's hand rides a Franka arm, which reaches much further; the simulated
stage is the part of that reach the writer uses: a line of text fits in it (`inhand write`
wraps lines to it, `writing_rl.task.strokes.glyph_lines`)."""


def _add_wrist_and_hand(spec: mujoco.MjSpec, world, params: SimParams) -> None:
    """The arm's Cartesian wrist stage (x, y, z slides) carrying the palm and three fingers."""
    hand, pen = params.hand, params.pen
    grasp = grasp_pose(hand, pen)
    z_palm = palm_height(params, params.wrist.start_clearance)
    # one body per slide axis (pytorch-kinematics wants the hand body as its root, below them)
    parent = world
    for axis_name, axis in (("x", [1, 0, 0]), ("y", [0, 1, 0]), ("z", [0, 0, 1])):
        stage = parent.add_body(
            name=f"wrist_{axis_name}_stage", pos=[0, 0, z_palm] if parent is world else [0, 0, 0]
        )
        stage.add_joint(
            name=f"wrist_{axis_name}",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=axis,
            range=[-STAGE_TRAVEL, STAGE_TRAVEL],
            damping=[params.wrist.servo_damping, 0.0, 0.0],
        )
        stage.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.005], mass=0.05, **_VISUAL_BITS)
        stage.gravcomp = 1.0  # the arm carries the hand's weight
        parent = stage
    palm = parent.add_body(name="hand")
    palm.gravcomp = 1.0
    palm.add_geom(
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[hand.base_radius + 0.012, 0.008],
        pos=[0, 0, 0.012],
        mass=params.wrist.hand_mass,
        rgba=[0.25, 0.25, 0.3, 1],
        **_VISUAL_BITS,
    )
    palm.add_site(name="palm", size=[0.003])
    for name in FINGERS:
        _add_finger(spec, palm, name, params, grasp)


def _add_pen(spec: mujoco.MjSpec, world, params: SimParams) -> None:
    """The free pen (tip capsule, barrel cylinder, a uniform rod's inertia) and the weld that
    holds it while the scripted grasp closes."""
    pen, physics = params.pen, params.physics
    pen_body = world.add_body(name="pen", pos=[0, 0, params.wrist.start_clearance])
    pen_body.add_freejoint(name="pen_free")
    pen_body.explicitinertial = True
    pen_body.mass = pen.mass
    # a uniform rod of the pen's length about its centre (the tip section's mass neglected)
    i_axial = 0.5 * pen.mass * pen.radius**2
    i_trans = pen.mass * (3 * pen.radius**2 + pen.length**2) / 12.0
    pen_body.ipos = [0, 0, pen.length / 2]
    pen_body.inertia = [i_trans, i_trans, i_axial]
    pen_body.add_geom(
        name="pen_tip",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        size=[pen.tip_radius],
        fromto=[0, 0, pen.tip_radius, 0, 0, pen.tip_length],
        rgba=[0.1, 0.1, 0.1, 1],
        friction=[pen.tip_friction, 0.005, 0.0001],
        condim=3,
        **_PEN_BITS,
    )
    pen_body.add_geom(
        name="pen_barrel",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[pen.radius],
        fromto=[0, 0, pen.tip_length, 0, 0, pen.length],
        rgba=[0.15, 0.35, 0.8, 1],
        friction=[pen.pad_friction, 0.005, 0.0001],
        condim=4,
        **_PEN_BITS,
    )
    pen_body.add_site(name="pen_tip_point", size=[0.001])
    # holds the pen in place while the scripted grasp closes (writing_rl.sim.grasp)
    # data: anchor (3), relative pose (7; a zero quaternion means "as in qpos0"), torque scale;
    # set in full because MjSpec's defaults are the connect constraint's (anchor 0 1 0)
    spec.add_equality(
        data=[0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0],
        name="pen_hold",
        type=mujoco.mjtEq.mjEQ_WELD,
        objtype=mujoco.mjtObj.mjOBJ_BODY,
        name1="pen",
        name2="world",
        active=True,
        solref=[2 * physics.timestep, 1.0],  # stiff: a 12 g pen must not sag onto the paper
    )


def _add_actuators(spec: mujoco.MjSpec, params: SimParams) -> None:
    """Position servos on the eight finger joints (Kp, Kd, friction, torque limit) and the
    wrist's three stiff stage servos."""
    hand = params.hand
    for joint, kp, kd in zip(FINGER_JOINTS, hand.kp, hand.kd, strict=True):
        spec.joint(joint).damping = [kd + hand.joint_viscous, 0.0, 0.0]
        spec.joint(joint).armature = hand.armature
        spec.joint(joint).frictionloss = hand.joint_friction
        act = spec.add_actuator(name=joint, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=kp)
        if hand.joint_load_torque:  # bias = b0 + b1 q + b2 qdot: a constant b0
            act.biasprm[0] = hand.joint_load_torque
        act.forcelimited = True
        act.forcerange = [-hand.torque_limit, hand.torque_limit]
        act.ctrllimited = True
        act.ctrlrange = list(spec.joint(joint).range)
    for joint in WRIST_JOINTS:
        act = spec.add_actuator(name=joint, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=params.wrist.servo_kp)


def _add_sensors(spec: mujoco.MjSpec) -> None:
    """Each fingertip's tactile array and pad-pen contact sensor; the tip-paper contact."""
    for name in FINGERS:
        spec.add_sensor(
            name=f"{name}_tactile",
            type=mujoco.mjtSensor.mjSENS_TACTILE,
            objtype=mujoco.mjtObj.mjOBJ_MESH,
            objname=f"{name}_taxel_mesh",
            reftype=mujoco.mjtObj.mjOBJ_GEOM,
            refname=f"{name}_taxels",
        )
        spec.add_sensor(
            name=f"{name}_pad_contact",
            type=mujoco.mjtSensor.mjSENS_CONTACT,
            objtype=mujoco.mjtObj.mjOBJ_GEOM,
            objname=f"{name}_pad",
            reftype=mujoco.mjtObj.mjOBJ_BODY,
            refname="pen",
            intprm=[_PAD_CONTACT_BITS, 2, CONTACT_SLOTS],
        )
    spec.add_sensor(
        name="tip_contact",
        type=mujoco.mjtSensor.mjSENS_CONTACT,
        objtype=mujoco.mjtObj.mjOBJ_GEOM,
        objname="paper",
        reftype=mujoco.mjtObj.mjOBJ_BODY,
        refname="pen",
        intprm=[_FOUND_FORCE, 2, CONTACT_SLOTS],
    )


_PAD_CONDIM = 6
_PAD_ROLLING = 0.002  # m: the soft pad's contact patch resists rolling (a ~2 mm lever)
_PAD_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)  # stiffer than default: less grasp creep
_FOUND_FORCE = 1 | 2  # contact sensor data bits: found, force
_PAD_CONTACT_BITS = 1 | 2 | 4  # the pads' also torque: how much of its friction cone each uses
CONTACT_SLOTS = 4  # contacts reported per contact sensor (reduce: largest force first)
CONTACT_SLOT_SIZE = 4  # found + force(3), in the contact frame (normal first)
PAD_CONTACT_SLOT_SIZE = 7  # found + force(3) + torque(3), in the contact frame


def make_model(params: SimParams) -> mujoco.MjModel:
    """Compile the model for `params`."""
    return make_spec(params).compile()


@dataclass(frozen=True)
class ModelIndex:
    """Addresses into qpos, ctrl and sensordata, looked up once per model.

    All index arrays are numpy int arrays usable on batched `[N, ...]` data.
    """

    finger_qpos: np.ndarray  # [8] qpos addresses of FINGER_JOINTS
    finger_qvel: np.ndarray  # [8]
    flexion: np.ndarray  # [6] positions of FLEXION_JOINTS within FINGER_JOINTS
    spread: np.ndarray  # [2] positions of SPREAD_JOINTS within FINGER_JOINTS
    wrist_qpos: np.ndarray  # [3]
    wrist_qvel: np.ndarray  # [3]
    finger_ctrl: np.ndarray  # [8] actuator ids of FINGER_JOINTS
    wrist_ctrl: np.ndarray  # [3]
    pen_qpos: int  # first of the pen free joint's 7 qpos (x, y, z, qw, qx, qy, qz)
    pen_qvel: int  # first of its 6 qvel
    pen_body: int
    hand_body: int
    tactile_adr: np.ndarray  # [3] sensordata address of each finger's depth block (128 values)
    pad_contact_adr: np.ndarray  # [3] sensordata address of each pad's contact sensor
    tip_contact_adr: int
    taxel_geom: np.ndarray  # [3] geom ids of the taxel shells
    pad_geom: np.ndarray  # [3]
    taxel_mesh_vert: np.ndarray  # [3] first vertex of each shell's mesh in mesh_vert
    pen_hold_eq: int
    num_taxels: int

    @classmethod
    def of(cls, model: mujoco.MjModel) -> ModelIndex:
        def jq(name: str) -> int:
            return int(model.jnt_qposadr[model.joint(name).id])

        def jv(name: str) -> int:
            return int(model.jnt_dofadr[model.joint(name).id])

        def act(name: str) -> int:
            return model.actuator(name).id

        def sadr(name: str) -> int:
            return int(model.sensor_adr[model.sensor(name).id])

        taxel_mesh = [model.mesh(f"{f}_taxel_mesh").id for f in FINGERS]
        return cls(
            finger_qpos=np.array([jq(j) for j in FINGER_JOINTS]),
            finger_qvel=np.array([jv(j) for j in FINGER_JOINTS]),
            flexion=np.array([FINGER_JOINTS.index(j) for j in FLEXION_JOINTS]),
            spread=np.array([FINGER_JOINTS.index(j) for j in SPREAD_JOINTS]),
            wrist_qpos=np.array([jq(j) for j in WRIST_JOINTS]),
            wrist_qvel=np.array([jv(j) for j in WRIST_JOINTS]),
            finger_ctrl=np.array([act(j) for j in FINGER_JOINTS]),
            wrist_ctrl=np.array([act(j) for j in WRIST_JOINTS]),
            pen_qpos=jq("pen_free"),
            pen_qvel=jv("pen_free"),
            pen_body=model.body("pen").id,
            hand_body=model.body("hand").id,
            tactile_adr=np.array([sadr(f"{f}_tactile") for f in FINGERS]),
            pad_contact_adr=np.array([sadr(f"{f}_pad_contact") for f in FINGERS]),
            tip_contact_adr=sadr("tip_contact"),
            taxel_geom=np.array([model.geom(f"{f}_taxels").id for f in FINGERS]),
            pad_geom=np.array([model.geom(f"{f}_pad").id for f in FINGERS]),
            taxel_mesh_vert=np.array([model.mesh_vertadr[m] for m in taxel_mesh]),
            pen_hold_eq=model.equality("pen_hold").id,
            num_taxels=int(model.mesh_vertnum[taxel_mesh[0]]),
        )


def taxel_frames_body(model: mujoco.MjModel, index: ModelIndex) -> tuple[np.ndarray, np.ndarray]:
    """Taxel positions and outward normals of each pad in its distal link's body frame.

    Returns (pos [3, T, 3] m, normal [3, T, 3] unit), T taxels in the array's order. The
    compiled taxel geom's frame is the mesh frame (MuJoCo re-centres meshes), so a taxel is
    geom_pos + R(geom_quat) mesh_vert; the shell is a sphere patch about the pad centre, so each
    normal is the centre-to-taxel direction.
    """
    pos, normal = [], []
    for f in range(3):
        geom = index.taxel_geom[f]
        start = index.taxel_mesh_vert[f]
        v = model.mesh_vert[start : start + index.num_taxels].astype(np.float64)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.geom_quat[geom])
        p = v @ rot.reshape(3, 3).T + model.geom_pos[geom]
        d = p - model.geom_pos[index.pad_geom[f]]
        pos.append(p)
        normal.append(d / np.linalg.norm(d, axis=1, keepdims=True))
    return np.stack(pos), np.stack(normal)
