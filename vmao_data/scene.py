"""Scene stage: N robosuite arms at a table, one built asset at a random pose, and a goal ghost.

``build_scene(SceneConfig) -> Scene``. Everything is drawn from ``cfg.seed``: the same seed gives the
same MJCF bytes (``Scene.xml``) and the same initial state (``Scene.data.qpos``).

Layout (world frame, metres; ``L, W = cfg.table_size``, ``H = cfg.table_height``; the arm spacing,
set-back, placement and goal come from the task profile, ``vmao_data.profiles``):

- table: a box geom (not a plane: MuJoCo plane-vs-mesh gives 3 contacts and thin objects rock),
  centred at x = y = 0, top at z = H, from robosuite's ``TableArena`` (floor, walls, lights);
- arms 0 and 1 ("two robots facing a table in parallel", paper 4.1): side by side behind the
  table's -x edge, base at ``(-(L/2 + 0.16 + setback), -/+ spacing/2)`` — (-0.56, -/+0.4) in the
  ``paper`` profile, (-0.81, -/+0.4) for laptops — both facing +x;
- arm 2 (three-part object, appendix): on the other side, base at ``(+(L/2 + 0.16), 0)`` =
  (+0.56, 0), facing -x;
- the arm bases sit on robosuite's mount at z = 0.912 (``Arm.base_pos`` holds the exact value);
- the object: drawn by the profile's placement rule (:class:`TaskPlacement`), its lowest collision
  vertex on the table top;
- the goal: drawn by the profile's goal rule (``paper``: lifted and tilted; ``tabletop``: a small
  motion on the table), plus new joint values, drawn as a translucent green copy of the visual
  meshes (static world bodies ``goal/LINK``, geom group 2, no collisions);
- ``cfg.n_cameras`` fixed scan cameras ``scan0..`` on a circle around the object, looking at it.

Arm joints are driven by robosuite's torque motors (``robotI_torq_*``; Operational Space Control
is the controller's job); grippers keep robosuite's position actuators, geared together and with
the paper's friction (``FINGER_CONTACT``, ``_couple_fingers``). Arms start at robosuite's neutral
pose turned out to the side (``_turned_out``), clear of the object and of each other. Geom groups: 0 robot/table
collision, 1 visuals, 2 goal ghost (and robosuite's eef-target markers), 3 object collision.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path

import mujoco
import numpy as np

from vmao_data.assets import load_asset
from vmao_data.errors import VmaoError
from vmao_data.control.linalg import axis_rotation, inv_pose, matmul, matmul_t, norm
from vmao_data.profiles import get_profile

ROBOTS = {"sawyer": "Sawyer", "panda": "Panda"}
BASE_X_OFFSET = 0.16  # robosuite: base at -(0.16 + table_length / 2) for the "table" arena
# The finger contact model (applied to every finger collision geom of both grippers). Priority 1
# makes the fingers' values the contact's, so gripper-object friction is the paper's 0.65 with a
# pyramidal cone for both robots (robosuite gives Panda's pads 2.0, Sawyer's 0, and MuJoCo would take
# the larger of the two geoms'), with torsional friction as the assets' hulls have (condim 4). The
# stiffer solref/solimp limit the creep of MuJoCo's soft contacts: with the defaults a plier held at
# its handle end turns in the fingers at ~2.5 deg/s under its own weight, far inside the friction
# cone; with these ~0.5 deg/s (timeconst 4 ms = 2 x the 2 ms timestep, MuJoCo's stability limit).
# robosuite's grippers are position servos (kp 1000 N/m, force limit 20 N): on a part the fingers
# stop short of their target, so the squeeze depends on the part's width — 6-9 N on a 1 cm pinch.
# A laptop carried by two pinches (base front, screen) puts ~16 N of its weight on the screen
# grasp's friction, and the arms' tracking lag adds internal forces on top: squeezing with 20 N per
# finger (kp 3000), the screen slid out of Panda's fingers in 6 of 10 sequential laptop_c episodes
# (1 of 10 succeeded; 5 of 10 at 40 N; 11778: 10 of 10). On the paper profile, 20 seeds, 40 N still
# left Panda / laptop_c / sequential at 12 of 20 (six slips of the screen), 50 N and 60 N at 17.
# GRIP_FORCE per finger is set to 60 N, for both grippers (one value, so that the robots compare on
# their arms, not their hands): below the Franka Hand's rated 70 N continuous grasping force; we
# found no rated figure for the Rethink electric gripper. With this gain the squeeze reaches it once
# the fingers stop 6 mm short of their target; a 1 cm lid, 5 mm per finger, is squeezed with 50 N.
GRIPPER_KP = 10000.0
GRIP_FORCE = 60.0  # N per finger (actuator force limit)
FINGER_COUPLING = (20000.0, 100.0)  # N/m, N s/m on the fingers' common motion (see _couple_fingers)
CAMERA_ARC = math.radians(200.0)  # the scan cameras spread over this arc, facing the arms
INITIAL_TURN = 0.6  # rad the arms' base joints start turned out from robosuite's neutral pose
RETHINK_EXTRA_CLOSE = 0.005  # m each Rethink finger closes beyond robosuite's limit (see below)
FINGER_CONTACT = dict(priority=1, condim=4, friction=[0.65, 0.02, 0.0001], solref=[0.004, 1.0],
                      solimp=[0.95, 0.99, 0.001, 0.5, 2.0])


class SceneError(VmaoError):
    """A scene that cannot be built from the given configuration."""


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """What to build. Lengths in metres, angles in radians (``camera_fovy`` in degrees).

    ``profile`` names the task profile (``vmao_data.profiles``): arm layout, placement and goal."""

    asset: str = "pliers_a"
    assets_dir: Path = Path("out/assets")
    robot: str = "sawyer"  # sawyer | panda
    n_arms: int = 2  # 2, or 3 for the three-part object
    seed: int = 0
    profile: str = "paper"  # paper | tabletop
    table_size: tuple[float, float] = (0.8, 0.8)  # x (towards the arms), y
    table_height: float = 0.8  # z of the table top
    table_thickness: float = 0.05
    table_friction: float = 1.0
    n_cameras: int = 4
    camera_radius: float = 0.6  # horizontal distance of the scan cameras from the object
    camera_height: float = 0.45  # scan cameras above the table top
    camera_fovy: float = 45.0
    ghost_rgba: tuple[float, float, float, float] = (0.2, 0.85, 0.3, 0.3)


@dataclasses.dataclass(frozen=True)
class Arm:
    """One robot arm with its gripper: names and ids in ``Scene.model``."""

    index: int
    robot: str  # sawyer | panda
    gripper: str  # robosuite gripper class, e.g. RethinkGripper
    prefix: str  # robosuite naming prefix, e.g. "robot0_"
    base_body: str
    base_pos: np.ndarray  # [3] world position of the arm base
    base_yaw: float  # heading of the arm (0: facing +x)
    joint_names: tuple[str, ...]  # arm joints, base to wrist
    joint_ids: np.ndarray  # [7]
    qpos_adr: np.ndarray  # [7] into data.qpos
    dof_adr: np.ndarray  # [7] into data.qvel / qfrc / the Jacobian columns
    actuator_names: tuple[str, ...]  # torque motors, one per arm joint
    actuator_ids: np.ndarray  # [7] into data.ctrl
    init_qpos: np.ndarray  # [7] initial pose: robosuite's neutral pose, turned out (see _turned_out)
    eef_site: str  # gripper's grip site (between the fingertips)
    eef_site_id: int
    gripper_joint_names: tuple[str, ...]
    gripper_qpos_adr: np.ndarray  # [G]
    gripper_dof_adr: np.ndarray  # [G]
    gripper_actuator_names: tuple[str, ...]
    gripper_actuator_ids: np.ndarray  # [G] position actuators (robosuite's)
    gripper_init_qpos: np.ndarray  # [G]
    finger_geoms: dict[str, tuple[str, ...]]  # {"left": names, "right": names} robosuite's finger geoms
    finger_geom_ids: dict[str, np.ndarray]  # same, as geom ids


@dataclasses.dataclass(frozen=True)
class ObjectConfiguration:
    """A configuration of the articulated object: where each part is and the joint values."""

    qpos: np.ndarray  # [7 + J] the object's qpos: root free joint (x y z qw qx qy qz), then joints
    part_poses: np.ndarray  # [P, 4, 4] world pose of each part body, asset part order
    joints: np.ndarray  # [J] joint values, asset joint order
    object_pose: np.ndarray  # [4, 4] object frame (asset.json's frame) in the world: yaw + table height


class ObjectKinematics:
    """The asset alone (free root, no table or arms): forward kinematics and resting height."""

    def __init__(self, spec: mujoco.MjSpec, info: dict):
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        name = info["name"]
        m = self.model
        self.part_body = np.array([m.body(p["body"]).id for p in info["parts"]])
        self.free_adr = int(m.jnt_qposadr[m.joint(f"{name}/free").id])
        self.joint_adr = np.array([m.jnt_qposadr[m.joint(j["mjcf"]).id] for j in info["joints"]], int)
        root = m.body(f"{name}/{info['root']}").id
        # The root body's pose in the object frame at home (its body pos/quat in the asset MJCF).
        self.root_home = _pose(m.body_pos[root], m.body_quat[root])
        collision = [g for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g]]
        self.collision = [(g, m.geom_bodyid[g], _mesh_vertices(m, g)) for g in collision]
        self.root_body = root

    @classmethod
    def from_asset(cls, info: dict) -> "ObjectKinematics":
        """From ``asset.json`` (as returned by ``load_asset``)."""
        return cls(_object_spec(info), info)

    def part_poses(self, root_pose: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """[P, 4, 4] world part poses for a root-part world pose [4, 4] and joint values [J]."""
        self.forward(matmul(root_pose, inv_pose(self.root_home)), joints)
        return np.stack([_pose(self.data.xpos[b], self.data.xquat[b]) for b in self.part_body])

    def forward(self, object_pose: np.ndarray, joints: np.ndarray) -> None:
        """Kinematics for the object frame's world pose [4, 4] and joint values [J]."""
        root = matmul(object_pose, self.root_home)
        self.data.qpos[self.free_adr:self.free_adr + 3] = root[:3, 3]
        self.data.qpos[self.free_adr + 3:self.free_adr + 7] = _quat(root[:3, :3])
        self.data.qpos[self.joint_adr] = joints
        mujoco.mj_kinematics(self.model, self.data)

    def lowest(self) -> tuple[float, float]:
        """(lowest z of all collision hulls, lowest z of the root part's hulls) after ``forward``."""
        low_all, low_root = np.inf, np.inf
        for g, body, v in self.collision:
            z = float((matmul(v, self.data.geom_xmat[g].reshape(3, 3)[2]) + self.data.geom_xpos[g][2]).min())
            low_all = min(low_all, z)
            if body == self.root_body:
                low_root = min(low_root, z)
        return low_all, low_root

    def extent(self, axis: int) -> tuple[float, float]:
        """(min, max) world coordinate ``axis`` of the root part's collision hulls after ``forward``."""
        lo, hi = np.inf, -np.inf
        for g, body, v in self.collision:
            if body == self.root_body:
                c = matmul(v, self.data.geom_xmat[g].reshape(3, 3)[axis]) + self.data.geom_xpos[g][axis]
                lo, hi = min(lo, float(c.min())), max(hi, float(c.max()))
        return lo, hi

    def part_points(self) -> list[np.ndarray]:
        """Per part, the world collision-hull vertices [V, 3] after ``forward`` (asset part order)."""
        out = []
        for b in self.part_body:
            v = [matmul_t(v, self.data.geom_xmat[g].reshape(3, 3)) + self.data.geom_xpos[g]
                 for g, body, v in self.collision if body == b]
            out.append(np.concatenate(v) if v else self.data.xpos[b][None].copy())
        return out

    def from_qpos(self, qpos: np.ndarray) -> ObjectConfiguration:
        """The configuration of an object qpos [7 + J] (root free joint, then joints)."""
        q = np.asarray(qpos, float).copy()
        self.data.qpos[self.free_adr:self.free_adr + 7] = q[:7]
        self.data.qpos[self.joint_adr] = q[7:]
        mujoco.mj_kinematics(self.model, self.data)  # normalises the quaternion internally
        poses = np.stack([_pose(self.data.xpos[b], self.data.xquat[b]) for b in self.part_body])
        root = _pose(self.data.xpos[self.root_body], self.data.xquat[self.root_body])
        return ObjectConfiguration(q, poses, q[7:].copy(), matmul(root, inv_pose(self.root_home)))

    def configuration(self, object_pose: np.ndarray, joints: np.ndarray) -> ObjectConfiguration:
        self.forward(object_pose, joints)
        poses = np.stack([_pose(self.data.xpos[b], self.data.xquat[b]) for b in self.part_body])
        qpos = np.concatenate([self.data.qpos[self.free_adr:self.free_adr + 7], self.data.qpos[self.joint_adr]])
        return ObjectConfiguration(qpos.copy(), poses, np.asarray(joints, float).copy(), object_pose.copy())


@dataclasses.dataclass
class Scene:
    """A compiled multi-arm scene. ``data`` is at the initial state; ``reset()`` gives a fresh copy.

    A scene placed on a :class:`SceneTemplate` shares the template's model: placing the next seed
    re-places that model, and the earlier scene refuses ``reset()`` from then on."""

    cfg: SceneConfig
    model: mujoco.MjModel
    data: mujoco.MjData
    asset: dict  # asset.json (with "dir")
    arms: tuple[Arm, ...]
    part_names: tuple[str, ...]  # asset part order
    part_body_ids: np.ndarray  # [P]
    object_joint_names: tuple[str, ...]  # MJCF names of the object joints, asset joint order
    object_qpos_adr: np.ndarray  # [7 + J] the root free joint's 7 entries, then one per joint
    object_dof_adr: np.ndarray  # [6 + J]
    geom_part: np.ndarray  # [ngeom] part index of each object geom, -1 elsewhere
    table_geom_id: int
    table_top_z: float
    camera_names: tuple[str, ...]  # the scan cameras
    ghost_body_ids: np.ndarray  # [P] static goal bodies
    initial: ObjectConfiguration
    goal: ObjectConfiguration
    _kin: ObjectKinematics = dataclasses.field(repr=False)
    _placement: "TaskPlacement" = dataclasses.field(repr=False)
    _xml: str | None = dataclasses.field(default=None, repr=False)
    _template: "SceneTemplate | None" = dataclasses.field(default=None, repr=False)
    _margin_models: dict = dataclasses.field(default_factory=dict, repr=False)

    @property
    def xml(self) -> str:
        """The whole scene as MJCF (``spec.to_xml()``); its keyframe "initial" is the initial state.
        Reloading it gives exactly ``model``. For a template's scene it is written on first use."""
        if self._xml is None:
            self._xml = self._template.xml_of(self)
        return self._xml

    def margin_model(self, geoms: np.ndarray, margin: float) -> mujoco.MjModel:
        """A copy of ``model`` whose ``geoms`` carry a collision ``margin`` (so that collision checks
        report near misses, as planning wants). Made once per template (placed with it) or scene."""
        owner = self if self._template is None else self._template
        key = (tuple(int(g) for g in geoms), float(margin))
        if key not in owner._margin_models:
            m = copy.copy(self.model)
            m.geom_margin[list(key[0])] = key[1]
            owner._margin_models[key] = m
        return owner._margin_models[key]

    def reset(self) -> mujoco.MjData:
        """A fresh MjData at the initial state (keyframe "initial"), forward kinematics done."""
        if self._template is not None and self._template.current is not self:
            raise SceneError(f"scene of seed {self.cfg.seed} was re-placed on its template (now seed "
                             f"{self._template.current.cfg.seed}); place it again")
        d = mujoco.MjData(self.model)
        mujoco.mj_resetDataKeyframe(self.model, d, 0)
        mujoco.mj_forward(self.model, d)
        return d

    def part_poses(self, data: mujoco.MjData) -> np.ndarray:
        """[P, 4, 4] world poses of the object parts in ``data`` (after kinematics)."""
        return np.stack([_pose(data.xpos[b], data.xquat[b]) for b in self.part_body_ids])

    def object_joints(self, data: mujoco.MjData) -> np.ndarray:
        """[J] object joint values in ``data``."""
        return data.qpos[self.object_qpos_adr[7:]].copy()

    def set_object(self, data: mujoco.MjData, config: ObjectConfiguration) -> None:
        """Put the object in ``config`` (zero velocity) and run forward kinematics."""
        data.qpos[self.object_qpos_adr] = config.qpos
        data.qvel[self.object_dof_adr] = 0.0
        mujoco.mj_forward(self.model, data)

    def sample_configuration(self, rng: np.random.Generator, around: ObjectConfiguration | None = None
                             ) -> ObjectConfiguration:
        """A random configuration by the task profile's rules: an initial one resting on the table,
        or, with ``around``, a goal for it. Joint values are new either way."""
        if around is None:
            return self._placement.initial(rng)
        return self._placement.goal_config(rng, around)

    def hold_arms(self, data: mujoco.MjData, kp: float = 200.0, kd: float = 20.0) -> None:
        """Set ``data.ctrl``: arm torques that keep each arm at its ``init_qpos`` (PD plus gravity and
        Coriolis compensation, clipped to the motor range), grippers at their initial opening."""
        for arm in self.arms:
            q = data.qpos[arm.qpos_adr]
            qd = data.qvel[arm.dof_adr]
            tau = kp * (arm.init_qpos - q) - kd * qd + data.qfrc_bias[arm.dof_adr]
            lo, hi = self.model.actuator_ctrlrange[arm.actuator_ids].T
            data.ctrl[arm.actuator_ids] = np.clip(tau, lo, hi)
            data.ctrl[arm.gripper_actuator_ids] = self.model.key_ctrl[0][arm.gripper_actuator_ids]

    def settle(self, data: mujoco.MjData, seconds: float = 0.5) -> mujoco.MjData:
        """Step ``data`` for ``seconds`` with the arms held still; returns ``data``."""
        for _ in range(int(round(seconds / self.model.opt.timestep))):
            self.hold_arms(data)
            mujoco.mj_step(self.model, data)
        return data


def build_scene(cfg: SceneConfig) -> Scene:
    """Compose the arms, table, object, goal ghost and scan cameras; place everything from the seed.
    The whole MJCF is composed and compiled for this seed (see :class:`SceneTemplate` for many seeds)."""
    setup = _Setup(cfg)
    placed = setup.draw(cfg.seed)
    spec, robots = _compose(setup, placed)
    xml = spec.to_xml()
    # The model is the XML's: reloading Scene.xml gives exactly this model and initial state (the XML
    # writer keeps 6 significant digits, so the spec's own compile differs by ~1e-7).
    model = mujoco.MjModel.from_xml_string(xml)
    scene = _Compiled(setup, model, robots).scene(cfg, placed)
    scene._xml = xml
    return scene


class SceneTemplate:
    """A scene compiled once per (asset, robot, arms, profile, ...), placed per seed.

    ``SceneTemplate(cfg).place(seed)`` gives the scene ``build_scene(replace(cfg, seed=seed))``
    gives — the same model, bit for bit, and the same initial state, goal and cameras — without
    composing and compiling the MJCF again: only what the seed decides is written into the model
    (the object's initial qpos in keyframe "initial", the goal ghost bodies' and the scan cameras'
    poses), through MuJoCo's own XML writer, parser and compiler (:func:`_seeded_values`), then
    ``mj_setConst`` recomputes what depends on them. Initial placement only: nothing changes during
    an episode. The scene shares this template's model, so one placed scene is live at a time."""

    def __init__(self, cfg: SceneConfig):
        self.setup = _Setup(cfg)
        placed = self.setup.draw(cfg.seed)
        self.spec, robots = _compose(self.setup, placed)
        self.model = mujoco.MjModel.from_xml_string(self.spec.to_xml())
        self._compiled = _Compiled(self.setup, self.model, robots)
        self._data = mujoco.MjData(self.model)  # for mj_setConst
        self.current: Scene | None = None
        self._written: _Placed | None = None
        self._margin_models: dict = {}  # Scene.margin_model's copies, placed with the model

    @property
    def cfg(self) -> SceneConfig:
        return self.setup.cfg

    def place(self, seed: int) -> Scene:
        """The scene of ``seed`` on this template's model (re-placing it)."""
        placed = self.setup.draw(seed)
        c = self._compiled
        values = _seeded_values(placed)
        for m in (self.model, *self._margin_models.values()):
            for b, (pos, quat, ipos, iquat) in zip(c.ghost_ids, values["bodies"]):
                m.body_pos[b], m.body_quat[b], m.body_ipos[b], m.body_iquat[b] = pos, quat, ipos, iquat
            for cam, (pos, quat) in zip(c.camera_ids, values["cameras"]):
                m.cam_pos[cam], m.cam_quat[cam] = pos, quat
            m.key_qpos[0][c.obj_adr] = values["qpos"]
            mujoco.mj_setConst(m, self._data if m is self.model else mujoco.MjData(m))
        self._written = placed
        self.current = c.scene(dataclasses.replace(self.cfg, seed=seed), placed, template=self)
        return self.current

    def xml_of(self, scene: Scene) -> str:
        """``scene``'s MJCF: this template's spec with the scene's placement written in."""
        if scene is not self.current:
            raise SceneError(f"scene of seed {scene.cfg.seed} is no longer placed on its template")
        placed = self._written
        for name, pos, quat in placed.ghosts:
            body = self.spec.body(name)
            body.pos, body.quat = pos, quat
        for name, pos, quat in placed.cameras:
            cam = self.spec.camera(name)
            cam.pos, cam.quat = pos, quat
        key = self.spec.key("initial")
        qpos = np.array(key.qpos)
        qpos[self._compiled.obj_adr] = placed.initial.qpos
        key.qpos = qpos
        return self.spec.to_xml()


@dataclasses.dataclass(frozen=True)
class _Placed:
    """What a seed decides in a scene: the object's initial and goal configurations (as drawn, before
    the XML's rounding), the goal ghost bodies' and the scan cameras' world poses (name, pos, quat)."""

    initial: ObjectConfiguration
    goal: ObjectConfiguration
    ghosts: tuple[tuple[str, np.ndarray, np.ndarray], ...]
    cameras: tuple[tuple[str, np.ndarray, np.ndarray], ...]


class _Setup:
    """A checked scene config with its asset, the asset's spec and kinematics, and the placement
    rules: everything a seed is drawn with."""

    def __init__(self, cfg: SceneConfig):
        if cfg.robot not in ROBOTS:
            raise SceneError(f"unknown robot {cfg.robot!r}; known: {', '.join(ROBOTS)}")
        if cfg.n_arms not in (2, 3):
            raise SceneError(f"n_arms must be 2 or 3, got {cfg.n_arms}")
        try:
            get_profile(cfg.profile)
        except ValueError as e:
            raise SceneError(str(e)) from None
        if cfg.n_cameras < 1:
            raise SceneError(f"n_cameras must be at least 1, got {cfg.n_cameras}")
        self.cfg = cfg
        self.info = load_asset(cfg.assets_dir, cfg.asset)
        self.obj_spec = _object_spec(self.info)
        self.kin = ObjectKinematics(self.obj_spec.copy(), self.info)
        self.placement = TaskPlacement(cfg, self.info, self.kin)

    def draw(self, seed: int) -> _Placed:
        """The initial and goal configurations of ``seed``, the goal ghost poses and the cameras."""
        cfg = self.cfg
        rng = np.random.default_rng(seed)
        try:
            initial = self.placement.initial(rng)
            goal = self.placement.goal_config(rng, initial)
        except SceneError as e:
            raise SceneError(f"seed {seed}: {e}") from None
        ghosts = tuple((f"goal/{p['name']}", T[:3, 3].copy(), _quat(T[:3, :3]))
                       for p, T in zip(self.info["parts"], goal.part_poses))
        # Scan cameras on an arc around the object, looking at its centre, on the side away from the
        # arms (behind a laptop at the robot-side edge a camera would look into the arms' pedestals).
        target = _bbox_centre(self.kin, initial)
        away = target[:2] - np.mean([b for b, _ in _base_layout(cfg, self.info["category"])[:cfg.n_arms]], axis=0)
        centre_az = math.atan2(away[1], away[0])
        cameras = []
        for k in range(cfg.n_cameras):
            az = centre_az + (CAMERA_ARC * (k / (cfg.n_cameras - 1) - 0.5) if cfg.n_cameras > 1 else 0.0)
            eye = np.array([target[0] + cfg.camera_radius * math.cos(az),
                            target[1] + cfg.camera_radius * math.sin(az), cfg.table_height + cfg.camera_height])
            cameras.append((f"scan{k}", eye, look_at_quat(eye, target)))
        return _Placed(initial, goal, ghosts, tuple(cameras))


def _compose(setup: _Setup, placed: _Placed) -> tuple[mujoco.MjSpec, list]:
    """The scene's spec (compiled, with keyframe "initial") and the robosuite (robot, gripper) pairs."""
    cfg, info, obj_spec = setup.cfg, setup.info, setup.obj_spec
    robots, task_xml = _robosuite_xml(cfg, info["category"])
    spec = mujoco.MjSpec.from_string(task_xml)
    spec.modelname = f"vmao_{info['name']}_{cfg.robot}x{cfg.n_arms}"
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL  # paper 4.1 (robosuite's base.xml says elliptic)
    spec.visual.global_.offwidth = 1920
    spec.visual.global_.offheight = 1440
    spec.attach(obj_spec, prefix="", frame=spec.worldbody.add_frame())
    for _, gripper in robots:
        for side in ("left", "right"):
            for g in gripper.important_geoms[f"{side}_finger"]:
                geom = spec.geom(g)
                for attr, value in FINGER_CONTACT.items():
                    setattr(geom, attr, value)
        _narrow_rethink_fingers(spec, gripper)
        _split_pads(spec, gripper)
        _couple_fingers(spec, gripper)
        for act in gripper.actuators:  # squeeze with GRIP_FORCE (see GRIPPER_KP)
            a = spec.actuator(act)
            a.gainprm[0] = GRIPPER_KP
            a.biasprm[1] = -GRIPPER_KP
            a.forcerange = [-GRIP_FORCE, GRIP_FORCE]

    # Goal ghost: the visual geoms of each part, translucent, in static world bodies.
    for p, (name, pos, quat) in zip(info["parts"], placed.ghosts):
        body = spec.worldbody.add_body(name=name, pos=pos, quat=quat)
        for g in _visual_geoms(obj_spec, p["body"]):
            body.add_geom(name=f"goal/{g.name}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=g.meshname,
                          pos=g.pos, quat=g.quat, rgba=list(cfg.ghost_rgba), contype=0, conaffinity=0,
                          group=2, density=0.0)
    for name, pos, quat in placed.cameras:
        spec.worldbody.add_camera(name=name, pos=pos, quat=quat, fovy=cfg.camera_fovy)

    model = spec.compile()
    _exclude_base_contacts(spec, model)
    model = spec.compile()
    arms = _turned_out(model, tuple(_arm(model, i, cfg, r, g) for i, (r, g) in enumerate(robots)))
    obj_adr, _ = _object_addresses(model, info)
    qpos = model.qpos0.copy()
    ctrl = np.zeros(model.nu)
    for arm in arms:
        qpos[arm.qpos_adr] = arm.init_qpos
        qpos[arm.gripper_qpos_adr] = arm.gripper_init_qpos
        for a in arm.gripper_actuator_ids:  # position actuators: target = the joint's initial value
            ctrl[a] = qpos[model.jnt_qposadr[model.actuator_trnid[a, 0]]]
    qpos[obj_adr] = placed.initial.qpos
    spec.add_key(name="initial", qpos=qpos, ctrl=ctrl, mpos=model.body_pos[model.body_mocapid >= 0].ravel(),
                 mquat=model.body_quat[model.body_mocapid >= 0].ravel())
    spec.compile()
    return spec, robots


class _Compiled:
    """The seed-independent parts of a scene, read from its compiled model once."""

    def __init__(self, setup: _Setup, model: mujoco.MjModel, robots: list):
        cfg, info = setup.cfg, setup.info
        self.setup, self.model = setup, model
        self.arms = _turned_out(model, tuple(_arm(model, i, cfg, r, g) for i, (r, g) in enumerate(robots)))
        self.obj_adr, self.obj_dof = _object_addresses(model, info)
        self.part_ids = np.array([model.body(p["body"]).id for p in info["parts"]])
        self.geom_part = np.full(model.ngeom, -1, np.int16)
        for i, b in enumerate(self.part_ids):
            self.geom_part[model.geom_bodyid == b] = i
        self.ghost_ids = np.array([model.body(f"goal/{p['name']}").id for p in info["parts"]])
        self.camera_names = tuple(f"scan{k}" for k in range(cfg.n_cameras))
        self.camera_ids = np.array([model.camera(n).id for n in self.camera_names])

    def scene(self, cfg: SceneConfig, placed: _Placed, template: SceneTemplate | None = None) -> Scene:
        """The Scene of ``placed`` on this model, whose keyframe holds the placement already."""
        setup, model, info = self.setup, self.model, self.setup.info
        kin = setup.kin
        initial = kin.from_qpos(model.key_qpos[0][self.obj_adr])
        goal = kin.from_qpos(np.array([float(f"{v:.6g}") for v in placed.goal.qpos]))
        scene = Scene(cfg=cfg, model=model, data=None, asset=info, arms=self.arms,
                      part_names=tuple(p["name"] for p in info["parts"]), part_body_ids=self.part_ids,
                      object_joint_names=tuple(j["mjcf"] for j in info["joints"]), object_qpos_adr=self.obj_adr,
                      object_dof_adr=self.obj_dof, geom_part=self.geom_part,
                      table_geom_id=model.geom("table_collision").id, table_top_z=cfg.table_height,
                      camera_names=self.camera_names, ghost_body_ids=self.ghost_ids, initial=initial, goal=goal,
                      _kin=kin, _placement=setup.placement, _template=template)
        if template is not None:
            template.current = scene
        scene.data = scene.reset()
        return scene


def _seeded_values(placed: _Placed) -> dict:
    """What the scene's model holds of a placement, computed by MuJoCo itself: the ghost bodies and
    cameras and the object's initial qpos go through the XML writer (6 significant digits, tiny
    values written as 0), the parser and the compiler (quaternions normalised; a massless body's
    inertial frame is its body frame) in a model of their own, as they do in the whole scene's XML.
    Returns ``{"bodies": [(pos, quat, ipos, iquat)] per ghost, "cameras": [(pos, quat)], "qpos": [7 + J]}``."""
    spec = mujoco.MjSpec()
    for name, pos, quat in placed.ghosts:
        spec.worldbody.add_body(name=name, pos=pos, quat=quat)
    for name, pos, quat in placed.cameras:
        spec.worldbody.add_camera(name=name, pos=pos, quat=quat)
    # The object's qpos as a keyframe of a stand-in with the same joint layout (a free root, then one
    # scalar joint per object joint): the compiler normalises a free joint's quaternion in a keyframe.
    body = spec.worldbody.add_body(name="object", mass=1.0, inertia=[1.0, 1.0, 1.0], explicitinertial=True)
    body.add_freejoint()
    for k in range(len(placed.initial.qpos) - 7):
        body = body.add_body(name=f"joint{k}", mass=1.0, inertia=[1.0, 1.0, 1.0], explicitinertial=True)
        body.add_joint(name=f"joint{k}", type=mujoco.mjtJoint.mjJNT_HINGE)
    spec.add_key(name="initial", qpos=placed.initial.qpos)
    m = mujoco.MjModel.from_xml_string(spec.to_xml())
    bodies = [(m.body_pos[b].copy(), m.body_quat[b].copy(), m.body_ipos[b].copy(), m.body_iquat[b].copy())
              for b in range(1, 1 + len(placed.ghosts))]
    return {"bodies": bodies, "cameras": [(m.cam_pos[c].copy(), m.cam_quat[c].copy()) for c in range(m.ncam)],
            "qpos": m.key_qpos[0].copy()}


# ----------------------------------------------------------------------------------------------
# composition


def _turned_out(model: mujoco.MjModel, arms: tuple[Arm, ...]) -> tuple[Arm, ...]:
    """The arms' initial pose: robosuite's neutral pose with the base joint turned ``INITIAL_TURN``
    towards the side away from the other arms. The neutral pose holds the gripper 0.45 m in front of
    the base, which for arms set back behind a laptop is over its screen: turned out, every arm
    starts clear of the object and of the others."""
    d = mujoco.MjData(model)
    bases = np.array([a.base_pos for a in arms])
    out = []
    for a in arms:
        others = np.delete(bases, a.index, axis=0).mean(axis=0)
        best = None
        for sign in (1.0, -1.0):
            q = a.init_qpos.copy()
            q[0] = float(np.clip(q[0] + sign * INITIAL_TURN, *model.jnt_range[a.joint_ids[0]]))
            d.qpos[a.qpos_adr] = q
            mujoco.mj_kinematics(model, d)
            dist = float(np.hypot(*(d.site_xpos[a.eef_site_id][:2] - others[:2])))
            if best is None or dist > best[0] + 1e-9:
                best = (dist, q)
        out.append(dataclasses.replace(a, init_qpos=best[1]))
    return tuple(out)


def _couple_fingers(spec: mujoco.MjSpec, gripper) -> None:
    """Gear the two fingers together, as the real grippers' are: a passive spring on the fingers'
    common motion (a fixed tendon, sum of both finger joints, rest length 0: symmetric).

    robosuite moves each finger on its own slide joint with its own force-limited servo, so a load
    along the closing axis — a laptop's weight on the lower finger of a pinch of its base — pushes
    both fingers one way at once until one hits its stop, the part sliding through the grasp. A
    spring rather than an equality constraint keeps the model free of equality constraints."""
    t = spec.add_tendon(name=f"{gripper.naming_prefix}finger_coupling", stiffness=FINGER_COUPLING[0],
                        damping=FINGER_COUPLING[1], springlength=[0.0, 0.0],
                        group=5, rgba=[0, 0, 0, 0])  # not drawn: scans and videos show no tendon
    for j in gripper.joints:
        t.wrap_joint(j, 1.0)


PAD_PATCH = 2  # each finger pad's face as PAD_PATCH x PAD_PATCH boxes (see _split_pads)


def pad_patch_names(pad: str) -> tuple[str, ...]:
    """The boxes added beside a pad geom by :func:`_split_pads` (the pad itself is the first)."""
    return tuple(f"{pad}_patch{k}" for k in range(1, PAD_PATCH * PAD_PATCH))


def _split_pads(spec: mujoco.MjSpec, gripper) -> None:
    """Each finger pad box as a grid of boxes covering the same face, volume and density.

    MuJoCo's convex collision makes one contact point per geom pair, so one pad box on a flat part
    is a point contact: the part turns about the pinch held by torsional friction alone, where a
    real pad's contact patch also carries a moment about the axes in its face (a laptop's weight
    about a pinch of its base's front). A grid of boxes gives one contact each, spread over the pad.
    Both grippers' pads face the other finger along their local y (checked in the tests)."""
    for side in ("left", "right"):
        for name in gripper.important_geoms[f"{side}_fingerpad"]:
            pad = spec.geom(name)
            if pad.type != mujoco.mjtGeom.mjGEOM_BOX:
                continue
            size = np.array(pad.size, float)
            sub = np.array([size[0] / PAD_PATCH, size[1], size[2] / PAD_PATCH])
            R = np.empty(9)
            mujoco.mju_quat2Mat(R, np.array(pad.quat, float))
            R = R.reshape(3, 3)
            centre = np.array(pad.pos, float)  # a copy: the spec's pos is a view that changes below
            offsets = [np.array([(2 * i + 1 - PAD_PATCH) * sub[0], 0.0, (2 * j + 1 - PAD_PATCH) * sub[2]])
                       for i in range(PAD_PATCH) for j in range(PAD_PATCH)]
            pad.size, pad.pos = sub, centre + matmul(R, offsets[0])
            for extra, off in zip(pad_patch_names(name), offsets[1:]):
                g = pad.parent.add_geom(name=extra, type=pad.type, size=sub, pos=centre + matmul(R, off),
                                        quat=pad.quat, density=pad.density, group=pad.group, rgba=pad.rgba,
                                        contype=pad.contype, conaffinity=pad.conaffinity)
                for attr, value in FINGER_CONTACT.items():
                    setattr(g, attr, value)


def _narrow_rethink_fingers(spec: mujoco.MjSpec, gripper) -> None:
    """Let the Rethink gripper's pads meet. robosuite's fingers stop with the pads 1 cm apart, too
    wide for a laptop lid (0.6-1 cm); the real electric gripper takes its fingers in several slots
    for different grip ranges, and this is the narrowest: each finger closes 5 mm further (the
    commanded range already reaches past the joint limit, so the grip force is unchanged)."""
    if type(gripper).__name__ != "RethinkGripper":
        return
    for j in gripper.joints:
        joint = spec.joint(j)
        lo, hi = joint.range
        if "_r_" in j or j.endswith("r_finger_joint"):
            joint.range = [lo, hi + RETHINK_EXTRA_CLOSE]
        else:
            joint.range = [lo - RETHINK_EXTRA_CLOSE, hi]


def _exclude_base_contacts(spec: mujoco.MjSpec, model: mujoco.MjModel) -> None:
    """Exclude contacts between each arm's first moving link and the static body it is mounted on.

    MuJoCo filters parent-child contacts only when the parent moves; a mount welded to the world
    does not, so Sawyer's link ``right_l0`` rests on ``right_arm_base_link`` with friction that
    holds joint 0 against the full motor torque.
    """
    for b in range(1, model.nbody):
        parent = model.body_parentid[b]
        if model.body_weldid[b] == b and parent > 0 and model.body_weldid[parent] == 0:
            spec.add_exclude(bodyname1=model.body(parent).name, bodyname2=model.body(b).name)


def _base_layout(cfg: SceneConfig, category: str) -> list[tuple[np.ndarray, float]]:
    """[((x, y), yaw)] of the three possible arm bases on the floor, by the task profile."""
    profile = get_profile(cfg.profile)
    x0 = cfg.table_size[0] / 2 + BASE_X_OFFSET
    back = x0 + profile.setback_for(category)
    half = profile.arm_spacing / 2
    return [(np.array([-back, -half]), 0.0), (np.array([-back, half]), 0.0), (np.array([x0, 0.0]), math.pi)]


def _robosuite_xml(cfg: SceneConfig, category: str) -> tuple[list, str]:
    """robosuite robots (with mount and default gripper) in the paper's layout, table arena, as MJCF."""
    import robosuite.models.robots as rs_robots
    from robosuite.models.arenas import TableArena
    from robosuite.models.bases import robot_base_factory
    from robosuite.models.grippers import gripper_factory
    from robosuite.models.tasks import ManipulationTask

    L, W = cfg.table_size
    bases = [(x, y, yaw) for (x, y), yaw in _base_layout(cfg, category)]
    robots = []
    for i in range(cfg.n_arms):
        robot = getattr(rs_robots, ROBOTS[cfg.robot])(idn=i)
        robot.add_base(robot_base_factory(robot.default_base, idn=i))
        gripper = gripper_factory(robot.default_gripper["right"], idn=i)
        robot.add_gripper(gripper)
        x, y, yaw = bases[i]
        robot.set_base_xpos(np.array([x, y, 0.0]))
        if yaw:
            robot.set_base_ori(np.array([0.0, 0.0, yaw]))
        robots.append((robot, gripper))
    arena = TableArena(table_full_size=(L, W, cfg.table_thickness), table_offset=(0, 0, cfg.table_height),
                       table_friction=(cfg.table_friction, 0.005, 0.0001))
    arena.set_origin([0, 0, 0])
    task = ManipulationTask(mujoco_arena=arena, mujoco_robots=[r for r, _ in robots])
    return robots, task.get_xml()


def _object_spec(info: dict) -> mujoco.MjSpec:
    """The asset's MJCF as a spec: keyframes deleted, mesh paths absolute, its main default named."""
    folder = Path(info["dir"])
    spec = mujoco.MjSpec.from_file(str(folder / info["mjcf"]))
    for k in list(spec.keys):
        spec.delete(k)
    for mesh in spec.meshes:
        mesh.file = str((folder / spec.meshdir / mesh.file).resolve())
    spec.meshdir = ""
    spec.default.name = f"{info['name']}/main"  # an unnamed nested default would not reload from to_xml()
    return spec


def _object_addresses(model: mujoco.MjModel, info: dict) -> tuple[np.ndarray, np.ndarray]:
    """([7 + J] qpos addresses, [6 + J] dof addresses) of the object: root free joint, then joints."""
    free = model.joint(f"{info['name']}/free").id
    joints = [model.joint(j["mjcf"]).id for j in info["joints"]]
    qpos = np.concatenate([model.jnt_qposadr[free] + np.arange(7), model.jnt_qposadr[joints]]).astype(int)
    dof = np.concatenate([model.jnt_dofadr[free] + np.arange(6), model.jnt_dofadr[joints]]).astype(int)
    return qpos, dof


def _visual_geoms(spec: mujoco.MjSpec, body: str) -> list:
    return [g for g in spec.body(body).geoms if g.contype == 0 and g.conaffinity == 0 and g.meshname]


def _arm(model: mujoco.MjModel, i: int, cfg: SceneConfig, robot, gripper) -> Arm:
    jid = np.array([model.joint(n).id for n in robot.joints])
    gj = np.array([model.joint(n).id for n in gripper.joints])
    fingers = {side: tuple(gripper.important_geoms[f"{side}_finger"]) +
               tuple(n for pad in gripper.important_geoms[f"{side}_fingerpad"] for n in pad_patch_names(pad)
                     if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) >= 0)
               for side in ("left", "right")}
    d = mujoco.MjData(model)  # the base is static (fixed mount): its pose does not depend on qpos
    mujoco.mj_kinematics(model, d)
    base_pos = d.xpos[model.body(f"{robot.naming_prefix}base").id].copy()
    return Arm(
        index=i, robot=cfg.robot, gripper=type(gripper).__name__, prefix=robot.naming_prefix,
        base_body=f"{robot.naming_prefix}base", base_pos=base_pos, base_yaw=math.pi if i == 2 else 0.0,
        joint_names=tuple(robot.joints), joint_ids=jid, qpos_adr=model.jnt_qposadr[jid].copy(),
        dof_adr=model.jnt_dofadr[jid].copy(), actuator_names=tuple(robot.actuators),
        actuator_ids=np.array([model.actuator(n).id for n in robot.actuators]),
        init_qpos=np.asarray(robot.init_qpos, float).copy(),
        eef_site=gripper.important_sites["grip_site"], eef_site_id=model.site(gripper.important_sites["grip_site"]).id,
        gripper_joint_names=tuple(gripper.joints), gripper_qpos_adr=model.jnt_qposadr[gj].copy(),
        gripper_dof_adr=model.jnt_dofadr[gj].copy(), gripper_actuator_names=tuple(gripper.actuators),
        gripper_actuator_ids=np.array([model.actuator(n).id for n in gripper.actuators]),
        gripper_init_qpos=np.asarray(gripper.init_qpos, float).copy(), finger_geoms=fingers,
        finger_geom_ids={s: np.array([model.geom(n).id for n in names]) for s, names in fingers.items()})


# ----------------------------------------------------------------------------------------------
# placement


# Joint draws per configuration before a scene is refused. 100 (with a mid-range fallback that
# checked nothing) left one of 120 three-stick scenes with its sticks' grasp regions too close.
JOINT_DRAWS = 2000


class TaskPlacement:
    """The profile's placement and goal rules bound to one asset (task orientation, closed joint
    ends, the root part's front): draws initial and goal configurations resting on or above the table."""

    def __init__(self, cfg: SceneConfig, info: dict, kin: ObjectKinematics):
        self.cfg, self.info, self.kin = cfg, info, kin
        profile = get_profile(cfg.profile)
        self.placement = profile.placement_for(info["category"])
        self.goal = profile.goal
        self.top = cfg.table_height
        self.edge_x = -cfg.table_size[0] / 2  # the robot-side table edge
        lo = np.array([j["range"][0] if j["range"] else -math.pi for j in info["joints"]], float)
        hi = np.array([j["range"][1] if j["range"] else math.pi for j in info["joints"]], float)
        home = np.array([j["home"] for j in info["joints"]], float)
        self.closed, self.opened = _closed_ends(kin, info, lo, hi, home)
        self.yaw0 = _task_yaw(info, kin, home, root_only=self.placement.overhang is not None) \
            if self.placement.face_arms else 0.0
        self.regions = _grasp_regions(info) if self.placement.part_gap else []

    def joints(self, rng: np.random.Generator) -> np.ndarray:
        """[J] joint values: uniform in the profile's share of each range, counted from the closed end."""
        p = self.placement
        span = self.opened - self.closed
        f = rng.uniform(p.open_fraction[0], p.open_fraction[1], size=len(span))
        f = p.joint_margin + (1 - 2 * p.joint_margin) * f
        return self.closed + f * span

    def _planar(self, rng: np.random.Generator, dyaw: float, joints: np.ndarray) -> np.ndarray:
        """[4, 4] table-plane pose (x, y, yaw = task orientation + ``dyaw``) by the placement rule.
        With an overhang, x puts the root part's front that far beyond the robot-side edge at the
        task orientation, and ``dyaw`` turns the object about the middle of that front, so the
        overhang holds where the front is grasped (not only at a corner)."""
        p = self.placement
        x, y = rng.uniform(*p.x), rng.uniform(*p.y)
        T = np.eye(4)
        T[:3, :3] = _rot_z(self.yaw0)
        if p.overhang is None:
            T[:3, :3] = _rot_z(self.yaw0 + dyaw)
            T[:2, 3] = x, y
            return T
        self.kin.forward(T, joints)
        front = self.edge_x - rng.uniform(*p.overhang)
        T[:2, 3] = front - self.kin.extent(0)[0], y
        turn = np.eye(4)
        turn[:3, :3] = _rot_z(dyaw)
        turn[:2, 3] = np.array([front, y]) - matmul(turn[:2, :2], np.array([front, y]))
        return matmul(turn, T)

    def _joints_resting(self, rng: np.random.Generator, T: np.ndarray, resting: bool = True,
                        side: np.ndarray | None = None) -> np.ndarray:
        """Joint values drawn (up to ``JOINT_DRAWS`` times) until, with ``resting``, no other part
        reaches below the root part, so the root lies flat on the table (a laptop screen folded below
        the base would tip it), and the parts' grasp regions keep ``part_gap`` apart where the
        profile asks (three sticks on one axis lying across each other leave the lower one nowhere
        to be pinched). ``side`` [J]: joint values whose signs the drawn ones keep
        (``Placement.goal_same_side``). No draw that meets the rules is a :class:`SceneError`."""
        for _ in range(JOINT_DRAWS):
            q = self.joints(rng)
            if side is not None:  # a joint on the other side is mirrored through zero (uniform stays uniform)
                q = np.where(np.sign(q) == np.sign(side), q, -q)
                if np.any(q < np.minimum(self.closed, self.opened)) or np.any(q > np.maximum(self.closed, self.opened)):
                    continue
            self.kin.forward(T, q)
            if resting:
                low_all, low_root = self.kin.lowest()
                if low_all < low_root - 1e-3:
                    continue
            if self.placement.part_gap and self._region_gap() < self.placement.part_gap:
                continue
            return q
        raise SceneError(f"asset {self.info['name']!r}, profile {self.cfg.profile!r}: no joint "
                         f"values in {JOINT_DRAWS} draws that rest the root part on the table"
                         + (f" with the grasp regions {self.placement.part_gap} m apart" if self.placement.part_gap
                            else ""))

    def _region_gap(self) -> float:
        """Smallest table-plane distance between the grasp regions of two parts, after ``forward``."""
        pts = []
        for b, local in zip(self.kin.part_body, self.regions):
            R = self.kin.data.xmat[b].reshape(3, 3)
            pts.append(((local[:, None, :] * R[None, :, :]).sum(-1) + self.kin.data.xpos[b])[:, :2])
        gap = np.inf
        for i in range(len(pts)):
            for j in range(i + 1, len(pts)):
                d = pts[i][:, None, :] - pts[j][None, :, :]
                gap = min(gap, float(np.sqrt((d * d).sum(-1).min())))
        return gap

    def initial(self, rng: np.random.Generator) -> ObjectConfiguration:
        """Resting on the table: xy and yaw from the placement rule, its lowest hull vertex on the top."""
        dyaw = rng.uniform(*self.placement.yaw)
        joints = self._joints_resting(rng, _rot_z4(self.yaw0 + dyaw))
        T = self._planar(rng, dyaw, joints)
        self.kin.forward(T, joints)
        T[2, 3] = self.top - self.kin.lowest()[0]
        return self.kin.configuration(T, joints)

    def goal_config(self, rng: np.random.Generator, initial: ObjectConfiguration) -> ObjectConfiguration:
        """The goal for ``initial``: lifted and tilted (paper) or a small motion on the table."""
        g = self.goal
        T0 = initial.object_pose
        T = np.eye(4)
        side = initial.joints if self.placement.goal_same_side else None
        if not g.lifted:
            yaw = math.atan2(T0[1, 0], T0[0, 0]) + rng.uniform(-g.yaw, g.yaw)
            T[:3, :3] = _rot_z(yaw)
            joints = self._joints_resting(rng, T, side=side)
            T[0, 3] = float(np.clip(T0[0, 3] + rng.uniform(-g.shift, g.shift), *self.placement.x))
            T[1, 3] = float(np.clip(T0[1, 3] + rng.uniform(-g.shift, g.shift), *self.placement.y))
            self.kin.forward(T, joints)
            T[2, 3] = self.top - self.kin.lowest()[0]
            return self.kin.configuration(T, joints)
        dyaw = math.atan2(T0[1, 0], T0[0, 0]) - self.yaw0
        joints = self._joints_resting(rng, T0, resting=False, side=side)
        x, y = self._planar(rng, dyaw, joints)[:2, 3]
        axis = rng.normal(size=3)
        axis /= norm(axis)
        T[:3, :3] = matmul(axis_rotation(axis, g.tilt), T0[:3, :3])
        T[:3, 3] = x, y, T0[2, 3] + rng.uniform(*g.lift)
        self.kin.forward(T, joints)
        low = self.kin.lowest()[0]
        if low < self.top + g.min_clearance:
            T[2, 3] += self.top + g.min_clearance - low
        return self.kin.configuration(T, joints)


def _closed_ends(kin: ObjectKinematics, info: dict, lo: np.ndarray, hi: np.ndarray, home: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """([J] closed end, [J] open end) of each joint range: the closed end is the limit at which the
    joint's child part comes nearest its parent (a laptop's folded screen, closed plier handles)."""
    names = [p["name"] for p in info["parts"]]
    parent = {p["name"]: p["parent"] for p in info["parts"]}
    closed, opened = lo.copy(), hi.copy()
    for k, j in enumerate(info["joints"]):
        if not j["range"]:
            continue
        child, par = names.index(j["part"]), names.index(parent[j["part"]])
        gap = []
        for v in (lo[k], hi[k]):
            q = home.copy()
            q[k] = v
            kin.forward(np.eye(4), q)
            c = kin.part_points()
            gap.append(norm(c[child].mean(0) - c[par].mean(0)))
        if gap[1] < gap[0]:
            closed[k], opened[k] = hi[k], lo[k]
    return closed, opened


def _grasp_regions(info: dict, max_points: int = 150) -> list[np.ndarray]:
    """Per part, up to ``max_points`` of its affordance points [N, 3] in the part's frame (evenly
    strided, deterministic)."""
    pts = np.load(Path(info["dir"]) / info["points"])
    out = []
    for i in range(len(info["parts"])):
        sel = np.flatnonzero((pts["part"] == i) & pts["affordance"].astype(bool))
        sel = sel[::max(1, len(sel) // max_points)]
        out.append(pts["xyz"][sel].astype(float))
    return out


def _task_yaw(info: dict, kin: ObjectKinematics, home: np.ndarray, root_only: bool) -> float:
    """The yaw that turns the object's grasp region towards the arms (-x): the direction from the
    first joint's axis (or the object's centre) to the affordance centroid at home, projected on
    the table, turned onto -x. ``root_only``: the root part's affordance (a laptop's base front)."""
    pts = np.load(Path(info["dir"]) / info["points"])
    kin.forward(np.eye(4), home)
    poses = np.stack([_pose(kin.data.xpos[b], kin.data.xquat[b]) for b in kin.part_body])
    sel = pts["affordance"].astype(bool)
    if root_only:
        sel &= pts["part"] == [p["name"] for p in info["parts"]].index(info["root"])
    part = pts["part"][sel]
    xyz = (poses[part, :3, :3] * pts["xyz"][sel].astype(float)[:, None, :]).sum(-1) + poses[part, :3, 3]
    d = xyz.mean(0)
    if info["joints"]:  # from the joint axis (the part of the offset along the axis says nothing)
        jid = kin.model.joint(info["joints"][0]["mjcf"]).id
        u = kin.data.xaxis[jid]
        d = d - kin.data.xanchor[jid]
        d = d - (d * u).sum() * u
    else:
        d = d - np.concatenate(kin.part_points()).mean(0)
    if np.hypot(d[0], d[1]) < 1e-6:
        return 0.0
    return math.pi - math.atan2(d[1], d[0])


def _bbox_centre(kin: ObjectKinematics, config: ObjectConfiguration) -> np.ndarray:
    kin.forward(config.object_pose, config.joints)
    pts = np.concatenate([matmul_t(v, kin.data.geom_xmat[g].reshape(3, 3)) + kin.data.geom_xpos[g]
                          for g, _, v in kin.collision])
    return (pts.min(0) + pts.max(0)) / 2


# ----------------------------------------------------------------------------------------------
# small geometry helpers


def _mesh_vertices(model: mujoco.MjModel, g: int) -> np.ndarray:
    """[V, 3] vertices of a mesh geom in the geom frame (MuJoCo re-centres meshes into it)."""
    mid = model.geom_dataid[g]
    if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH or mid < 0:
        raise SceneError(f"object geom {model.geom(g).name!r} is not a mesh")
    a, n = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
    return model.mesh_vert[a:a + n].astype(float)


def _rot_z4(yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rot_z(yaw)
    return T


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pose(pos, quat) -> np.ndarray:
    """[4, 4] from a position and a MuJoCo quaternion (w x y z)."""
    T = np.eye(4)
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, float))
    T[:3, :3] = R.reshape(3, 3)
    T[:3, 3] = pos
    return T


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, float).ravel())
    return q


def look_at_quat(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """MuJoCo camera quaternion (w x y z) for a camera at ``eye`` looking at ``target``, world z up.
    A MuJoCo camera looks along its -z axis with +y up."""
    f = np.asarray(target, float) - np.asarray(eye, float)
    f /= norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    if norm(right) < 1e-9:  # looking straight down or up
        right = np.array([1.0, 0.0, 0.0])
    right /= norm(right)
    up = np.cross(right, f)
    return _quat(np.stack([right, up, -f], axis=1))
