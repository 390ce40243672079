"""The lean stepper: ManiSkill's scenes, pgsim's per-step path (docs/results.md, "ManiSkill3 tasks: the lean stepper").

A ManiSkill CPU `env.step()` of PushCube spends ~80% of its time in torch bookkeeping for a batch of one (tensor
conversions, `Pose` objects, the controller's indexing), not in PhysX. This env builds and resets every slot through
ManiSkill exactly as `ManiSkillBatchEnv` does (same `gym.make`, same seeded reset, same scene, robot, materials
and drives), and replaces only what one control step does:

  1. the action: clipped to [-1, 1] and scaled to each sub-controller's range, in float32 with torch's operation
     order (`gym_utils.clip_and_scale_action`: 0.5 (high + low) + (0.5 (high - low)) a);
  2. the drive targets: under `pd_joint_delta_pos` arm = its joints' qpos + the scaled delta; under
     `pd_ee_delta_pos` arm = the controller's CLIK solution for (scaled delta) x (end effector in the base frame),
     the poses in float32 numpy with ManiSkill's `Pose` arithmetic, the solve the controller's own pinocchio call
     (`_ee_targets`); gripper = the scaled position, its mimic joint = that target x multiplier + offset
     (ManiSkill's `PDJointPosMimicController`);
  3. the substeps: `scene.px.step()` x sim_freq / control_freq (these tasks hook nothing around a substep);
  4. the readout, for all slots at once in numpy over SAPIEN's float32 objects: the observation (qpos, qvel,
     tcp pose, goal, object pose), the `normalized_dense` reward, success, termination (= success) and truncation
     (elapsed >= max_episode_steps), with ManiSkill's float32 arithmetic and operation order.

Bit-identical, at every step (tests/test_lean_stepper.py checks each): the drive targets, the whole physics state,
observations, rewards, success, termination, truncation and the effort diagnostics. Two of ManiSkill's float32
operations are not plain IEEE arithmetic, and are reproduced exactly:
  * `torch.linalg.norm` over 2 and 3 components, which torch's CPU kernel accumulates as a chain of fused
    multiply-adds (`_norm`; the FMA is exact in float64 plus a tie correction);
  * `torch.tanh`, SLEEF's vectorised tanhf, which numpy's float32 tanh differs from by one ulp on ~25% of
    arguments: the rewards' tanh terms of all slots go through one torch.tanh call (an element's result does not
    depend on the batch around it).
So a cell computes the same bytes whichever stepper runs it, and the stepper is not part of any cell id.

PokeCube-v1's readout (a grasp test over contact impulses, Euler angles through atan2, a quaternion product) is
`_poke_cube`: the same float32 arithmetic in numpy over all slots, with torch's own kernels where its results are
not plain IEEE arithmetic (atan2 as ManiSkill's strided indexing reaches it, tanh, a 7-joint norm), and ManiSkill's
own functions, row by row, for the rare grasp-angle test.

The lean stepper mirrors mani-skill == LEAN_MANISKILL_VERSION's task and controller code, and refuses to run on any
other version.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import metadata

import numpy as np

from pgsim.errors import CellError
from pgsim.schema.registry import LEAN_CONTROL_MODES, LEAN_MANISKILL_VERSION, LEAN_TASKS, lean_covers
from pgsim.schema.spec import ResolvedEnv
from pgsim.workers.envs.maniskill import ManiSkillBatchEnv

F32 = np.float32


class LeanStepperError(CellError, ValueError):
    """The lean stepper cannot mirror this env (another ManiSkill version, task or controller): one line."""


def check_version() -> None:
    """Refuse any mani-skill other than the one whose task and controller code the lean stepper mirrors."""
    found = metadata.version("mani-skill")
    if found != LEAN_MANISKILL_VERSION:
        raise LeanStepperError(f"the lean stepper mirrors mani-skill {LEAN_MANISKILL_VERSION}'s task and controller "
                               f"code, but mani-skill {found} is installed: install mani-skill=="
                               f"{LEAN_MANISKILL_VERSION}, or set env.stepper: maniskill")


def _fma(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """float32 fused multiply-add, exactly: a*b is exact in float64 (24+24 bits), a*b + c rounds once in float64
    (TwoSum keeps what it dropped), and the one case where rounding that to float32 is not the single rounding of
    the exact value (a float64 result exactly halfway between two float32 values) is resolved by the residual."""
    product = a.astype(np.float64) * b.astype(np.float64)
    c64 = c.astype(np.float64)
    total = product + c64
    virtual = total - product
    residual = (product - (total - virtual)) + (c64 - virtual)
    rounded = total.astype(np.float32)
    back = rounded.astype(np.float64)
    # a tie in float32: total sits exactly between `rounded` and its neighbour on the side of total - back
    neighbour = np.nextafter(rounded, np.where(total > back, np.inf, -np.inf).astype(np.float32))
    tie = (back != total) & (np.abs(neighbour.astype(np.float64) - total) == np.abs(back - total)) & (residual != 0)
    if tie.any():
        toward = (residual > 0) == (neighbour.astype(np.float64) > back)
        rounded = np.where(tie & toward, neighbour, rounded)
    return rounded


def _norm(vectors: np.ndarray) -> np.ndarray:
    """torch.linalg.norm(x, axis=1) of float32 rows with 2 or 3 components, bit for bit: sqrt of
    fma(x_k, x_k, ... fma(x_1, x_1, x_0 * x_0))."""
    total = vectors[:, 0] * vectors[:, 0]
    for k in range(1, vectors.shape[1]):
        total = _fma(vectors[:, k], vectors[:, k], total)
    return np.sqrt(total)


def _one_minus_tanh(*distances: np.ndarray) -> list[np.ndarray]:
    """1 - tanh(5 d) for each array of distances, in float32. The tanh is torch's own kernel (SLEEF's vectorised
    tanhf, as ManiSkill's reward calls it), all arguments in one call: numpy's float32 tanh rounds differently in
    ~25% of arguments, and torch's result for an element does not depend on the batch around it (tested)."""
    import torch

    arguments = F32(5) * np.stack(distances)
    return list(F32(1) - torch.tanh(torch.from_numpy(arguments)).numpy())


def _push_cube(reads: dict[str, np.ndarray], half: float, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """PushCubeEnv.evaluate and compute_normalized_dense_reward (mani-skill 3.0.1), float32 over slots."""
    obj, goal, tcp = reads["obj_p"], reads["goal_p"], reads["tcp_p"]
    success = (_norm(obj[:, :2] - goal[:, :2]) < F32(radius)) & (obj[:, 2] < F32(half + 5e-3))
    to_push = (obj + np.array([-half - 0.005, 0, 0], dtype=F32)) - tcp
    push_distance = _norm(to_push)
    reaching, place, z_reward = _one_minus_tanh(push_distance, _norm(obj[:, :2] - goal[:, :2]),
                                                np.abs(obj[:, 2] - F32(half)))
    reached = (push_distance < F32(0.01)).astype(F32)
    reward = reaching + place * reached
    reward = reward + place * z_reward * reached
    reward[success] = 4
    return reward / F32(4.0), success


def _pull_cube(reads: dict[str, np.ndarray], half: float, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """PullCubeEnv.evaluate and compute_normalized_dense_reward (mani-skill 3.0.1), float32 over slots."""
    obj, goal, tcp = reads["obj_p"], reads["goal_p"], reads["tcp_p"]
    goal_distance = _norm(obj[:, :2] - goal[:, :2])
    success = goal_distance < F32(radius)
    to_pull = (obj + np.array([half + 2 * 0.005, 0, 0], dtype=F32)) - tcp
    pull_distance = _norm(to_pull)
    reaching, place = _one_minus_tanh(pull_distance, goal_distance)
    reached = (pull_distance < F32(0.01)).astype(F32)
    reward = reaching + place * reached
    reward[success] = 3
    return reward / F32(3.0), success


def _yaw(q: np.ndarray):
    """matrix_to_euler_angles(quaternion_to_matrix(q), "XYZ")[:, 2] (mani-skill 3.0.1), bit for bit: the two matrix
    entries it reads, with quaternion_to_matrix's float32 arithmetic, then torch's atan2 over strided columns, as
    ManiSkill indexes them out of the matrix (torch's strided atan2 is the scalar libm one, not its vectorised
    SLEEF kernel, which rounds differently)."""
    import torch

    r, i, j, k = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    squares = q * q
    two_s = F32(2) / (((squares[:, 0] + squares[:, 1]) + squares[:, 2]) + squares[:, 3])
    row = torch.from_numpy(np.stack([F32(1) - two_s * (j * j + k * k), two_s * (i * j - k * r)], axis=1))
    return torch.atan2(-row[..., 1], row[..., 0]).numpy()


def _poke_cube(reads: dict[str, np.ndarray], env) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PokeCubeEnv's observation extras, evaluate and compute_normalized_dense_reward (mani-skill 3.0.1) for all
    slots at once, in float32 with ManiSkill's operation order: the quaternion product with the peg-head offset,
    the yaw of the peg head and the cube (`_yaw`), the grasp test over the fingers' contact impulses (its angle only
    where a finger pushes hard enough to count), and the rewards' tanh terms in one torch call. The 7-joint speed
    norm is torch's own kernel over the same strided view ManiSkill takes of qvel. Returns (observation extras,
    normalized reward, success)."""
    import torch

    qvel = reads["qvel"]
    tcp_p, cube_p, peg_p, goal_p = reads["tcp_p"], reads["obj_p"], reads["peg_p"], reads["goal_p"]
    peg_q = reads["peg_q"]
    offsets_p = env.peg_head_offsets.p.numpy().reshape(1, 3)
    offsets_q = env.peg_head_offsets.q.numpy().reshape(4)
    peg_head_pos = peg_p + offsets_p
    extras = np.concatenate([tcp_p, reads["tcp_q"], cube_p, reads["obj_q"], peg_p, peg_q, peg_p, peg_p - tcp_p,
                             cube_p - peg_p, goal_p - cube_p, peg_head_pos - cube_p], axis=1)
    is_cube_placed = _norm(cube_p[:, :2] - goal_p[:, :2]) < F32(env.goal_radius)
    head_q = _standardized(_quaternion_product(peg_q, offsets_q.reshape(1, 4)))
    angle_diff = np.abs(_yaw(head_q) - _yaw(reads["obj_q"]))
    head_to_cube_dist = _norm(peg_head_pos[:, :2] - cube_p[:, :2])
    is_peg_cube_fit = (angle_diff < F32(0.05)) & (head_to_cube_dist <= F32(env.cube_half_size + 0.005))
    timestep = F32(env.scene.px.timestep)
    l_forces = reads["impulse_left"].astype(F32) / timestep
    r_forces = reads["impulse_right"].astype(F32) / timestep
    lflag = _pushes_within(torch.from_numpy(_norm(l_forces) >= F32(0.5)), torch.from_numpy(reads["finger1_q"]),
                           torch.from_numpy(l_forces), 1.0).numpy()
    rflag = _pushes_within(torch.from_numpy(_norm(r_forces) >= F32(0.5)), torch.from_numpy(reads["finger2_q"]),
                           torch.from_numpy(r_forces), -1.0).numpy()
    is_robot_static = np.abs(qvel[:, :-2]).max(axis=1) <= F32(0.2)
    success = is_cube_placed & is_robot_static
    tcp_to_peg_dist = _norm(tcp_p - peg_p)
    reached = tcp_to_peg_dist < F32(0.01)
    joint_speed = torch.linalg.norm(torch.from_numpy(qvel)[..., :-2], axis=1).numpy()
    arguments = F32(5) * np.stack([tcp_to_peg_dist, angle_diff, head_to_cube_dist, _norm(goal_p - cube_p),
                                   joint_speed])
    reaching, align, close, place, static = F32(1) - torch.tanh(torch.from_numpy(arguments)).numpy()
    reward = F32(2) * reaching
    is_peg_grasped = lflag & rflag & reached
    reward[is_peg_grasped] = ((F32(4) + close) + align)[is_peg_grasped]
    is_peg_cube_fit = is_peg_cube_fit & is_peg_grasped
    reward[is_peg_cube_fit] = (F32(7) + place)[is_peg_cube_fit]
    reward[is_cube_placed] += static[is_cube_placed]
    reward[success] = 10
    return extras, reward / F32(10), success


def _pushes_within(strong, finger_q, forces, sign: float, max_angle: float = 85):
    """Panda.is_grasping's flag per finger: force >= min_force and the angle between the finger's opening direction
    (sign x the second column of its rotation matrix) and the force <= max_angle. The angle is computed only where
    the force is strong enough (elsewhere the flag is False whatever it is), one row at a time as ManiSkill computes
    it (`einsum` over a batch is not guaranteed to round a row as over one)."""
    import torch
    from mani_skill.utils import common
    from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix

    flag = torch.zeros_like(strong)
    for row in torch.nonzero(strong).reshape(-1).tolist():
        direction = quaternion_to_matrix(finger_q[row:row + 1])[..., :3, 1]
        direction = direction if sign > 0 else -direction
        angle = common.compute_angle_between(direction, forces[row:row + 1])
        flag[row] = bool(torch.rad2deg(angle)[0] <= max_angle)
    return flag


# task -> (reads, cube half size, goal radius) -> (normalized reward, success); PokeCube's (_poke_cube) also
# builds the observation's extras
READOUTS = {"PushCube-v1": _push_cube, "PullCube-v1": _pull_cube}


def _quaternion_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """rotation_conversions.quaternion_raw_multiply over (slots, 4) float32 rows (or one row, broadcast), in its
    operation order."""
    aw, ax, ay, az = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bw, bx, by, bz = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=1)


_CONJUGATE = np.array([1, -1, -1, -1], dtype=F32)


def _rotate(q: np.ndarray, points: np.ndarray) -> np.ndarray:
    """rotation_conversions.quaternion_apply: q (0, p) q*, two raw products, the conjugate as a product with
    [1, -1, -1, -1] (so a zero's sign comes out as torch's)."""
    as_quaternion = np.concatenate([np.zeros((len(points), 1), dtype=F32), points], axis=1)
    return _quaternion_product(_quaternion_product(q, as_quaternion), q * _CONJUGATE)[:, 1:]


def _standardized(q: np.ndarray) -> np.ndarray:
    """rotation_conversions.standardize_quaternion: each row with a negative real part negated."""
    return np.where(q[:, :1] < 0, -q, q)


def _compose(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ManiSkill's `Pose.__mul__`: q = standardize(q1 q2), p = p1 + rotate(q1, p2)."""
    return p1 + _rotate(q1, p2), _standardized(_quaternion_product(q1, q2))


def _invert(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ManiSkill's `Pose.inv`: the vector part of q negated, p = rotate(that, -p)."""
    inverse = q.copy()
    inverse[:, 1:] = -inverse[:, 1:]
    return _rotate(inverse, -p), inverse


class _EndEffector:
    """One slot's `pd_ee_delta_pos` arm (ManiSkill's `PDEEPosController`, root_translation frame, no virtual
    target): its root and end-effector links and its own CLIK solver (SAPIEN's pinocchio model, which the
    controller's `Kinematics` built), with the index maps the controller's `compute_ik` applies. `failures`
    counts the solves that did not converge (where the arm's target is its own qpos, as ManiSkill's)."""

    def __init__(self, part):  # _Drive has refused a controller that interpolates or keeps a target
        kinematics = part.kinematics
        self.root, self.link = part.root_link._objs[0], part.ee_link._objs[0]
        self.model, self.end_link = kinematics.pmodel, int(kinematics.end_link_idx)
        self.mask = kinematics.qmask  # passed on as the controller passes it
        self.active = kinematics.pmodel_active_joint_indices.numpy().astype(np.int64)
        self.controlled = kinematics.pmodel_controlled_joint_indices.numpy().astype(np.int64)
        self.arm = part.active_joint_indices.numpy().astype(np.int64)
        self.law = (self.active, self.controlled, self.arm, kinematics.qmask.numpy(), np.int64(self.end_link),
                    np.frombuffer(kinematics.urdf_path.encode(), dtype=np.uint8))
        self.failures = 0

    def solve(self, position: np.ndarray, rotation: np.ndarray, qpos: np.ndarray) -> np.ndarray:
        """Kinematics.compute_ik on the CPU: the same pinocchio call with the same inputs (the target as the
        sapien.Pose that `Pose.sp` makes, q0 in the model's joint order); float32 as `common.to_tensor` casts."""
        import sapien

        result, success, _ = self.model.compute_inverse_kinematics(
            self.end_link, sapien.Pose(position, rotation), initial_qpos=qpos[self.active],
            active_qmask=self.mask, max_iterations=100)
        if success:
            return np.asarray(result)[self.controlled].astype(F32)
        self.failures += 1
        return qpos[self.arm]


def _ee_targets(end_effectors: list, deltas: np.ndarray, qpos: np.ndarray, arm: np.ndarray) -> np.ndarray:
    """PDEEPosController.set_action for every slot: the end effector's pose in the base frame (root.inv() * ee)
    and the target pose delta * that, for all slots at once in float32 with ManiSkill's operation order; then
    each slot's own IK solve. (slots, arm joints) float32."""
    count = len(deltas)
    roots = [end.root.entity_pose for end in end_effectors]
    links = [end.link.entity_pose for end in end_effectors]
    inverse_p, inverse_q = _invert(np.stack([pose.p for pose in roots]), np.stack([pose.q for pose in roots]))
    base_p, base_q = _compose(inverse_p, inverse_q, np.stack([pose.p for pose in links]),
                              np.stack([pose.q for pose in links]))
    identity = np.zeros((count, 4), dtype=F32)
    identity[:, 0] = 1
    target_p, target_q = _compose(deltas, identity, base_p, base_q)
    out = np.empty((count, len(arm)), dtype=F32)
    for index, end in enumerate(end_effectors):
        out[index] = end.solve(target_p[index], target_q[index], qpos[index])
    return out


@dataclass(frozen=True)
class _Part:
    """One sub-controller of a slot's controller: the action columns it reads, its action scaling, the joints it
    drives (and their indices in qpos), and its law's constants: a mimic gripper's index maps, multiplier and
    offset; an end-effector arm's IK index maps and model (`_EndEffector.law`); nothing for a joint-delta arm."""

    kind: str  # "delta" (PDJointPosController, use_delta), "mimic" (PDJointPosMimicController), "ee" (PDEEPos)
    start: int
    end: int
    center: np.ndarray  # 0.5 (high + low), float32
    half_range: np.ndarray  # 0.5 (high - low), float32
    joints: list
    indices: np.ndarray
    law: tuple = ()

    def key(self) -> tuple:
        """Everything that decides the targets, as bytes: two parts with one key map actions alike."""
        return (self.kind, self.start, self.end, self.center.tobytes(), self.half_range.tobytes(),
                self.indices.tobytes(), tuple(np.asarray(constant).tobytes() for constant in self.law))


class _Drive:
    """One slot's controller as numpy (`pd_joint_delta_pos` or `pd_ee_delta_pos`): which action columns drive which
    joints, how."""

    def __init__(self, env):
        from mani_skill.agents.controllers.pd_ee_pose import PDEEPosController
        from mani_skill.agents.controllers.pd_joint_pos import PDJointPosController, PDJointPosMimicController

        controller = env.agent.controller
        self.parts: list[_Part] = []
        self.end_effector: _EndEffector | None = None
        for uid, part in controller.controllers.items():
            start, end = controller.action_mapping[uid]
            config = part.config
            if config.interpolate or config.use_target or not config.normalize_action:
                raise LeanStepperError(f"controller {uid} of {env.spec.id} interpolates, keeps a target or takes "
                                       "raw actions: the lean stepper mirrors pd_joint_delta_pos and "
                                       "pd_ee_delta_pos only")
            low = part.action_space_low.numpy().astype(F32)
            high = part.action_space_high.numpy().astype(F32)
            common = (start, end, F32(0.5) * (high + low), F32(0.5) * (high - low),
                      [joint._objs[0] for joint in part.joints], part.active_joint_indices.numpy().astype(np.int64))
            if type(part) is PDJointPosMimicController and not config.use_delta:
                mimic = (part.mimic_joint_indices.numpy().reshape(-1), part.mimic_control_joint_indices.numpy()
                         .reshape(-1), part._multiplier.numpy().astype(F32), part._offset.numpy().astype(F32),
                         part.control_joint_indices.numpy().reshape(-1))
                self.parts.append(_Part("mimic", *common, law=mimic))
            elif type(part) is PDJointPosController and config.use_delta:
                self.parts.append(_Part("delta", *common))
            elif type(part) is PDEEPosController and config.use_delta and config.frame == "root_translation":
                self.end_effector = _EndEffector(part)
                self.parts.append(_Part("ee", *common, law=self.end_effector.law))
            else:
                raise LeanStepperError(f"controller {uid} ({type(part).__name__}) of {env.spec.id} is not one the "
                                       "lean stepper mirrors (pd_joint_delta_pos or pd_ee_delta_pos: a delta arm "
                                       "and a mimic gripper)")
        self.joints = [joint for part in self.parts for joint in part.joints]

    def targets(self, actions: np.ndarray, qpos: np.ndarray,
                end_effectors: list[_EndEffector | None] | None = None) -> np.ndarray:
        """The drive target of every driven joint (float32), in `self.joints` order, for (slots, act_dim) actions
        and (slots, dof) joint positions: elementwise, so a slot's row is what it would be alone. An end-effector
        arm also takes each slot's own `_EndEffector` (its links' poses and its IK solver)."""
        clipped = np.clip(actions, F32(-1), F32(1))
        out = []
        for part in self.parts:
            scaled = part.center + part.half_range * clipped[:, part.start:part.end]
            if part.kind == "delta":
                out.append(qpos[:, part.indices] + scaled)
            elif part.kind == "ee":
                assert end_effectors is not None  # the env passes every slot's, built at its reset
                out.append(_ee_targets(end_effectors, scaled, qpos, part.indices))
            else:
                mimic_index, mimic_control, multiplier, offset, control = part.law
                target = np.zeros((len(actions), len(part.indices)), dtype=F32)
                target[:, control] = scaled
                target[:, mimic_index] = target[:, mimic_control] * multiplier + offset
                out.append(target)
        return np.concatenate(out, axis=1)

    def same_law(self, other: _Drive) -> bool:
        """Whether another slot's controller maps actions to targets exactly as this one (same ranges, joints)."""
        return [part.key() for part in self.parts] == [part.key() for part in other.parts]


class LeanManiSkillBatchEnv(ManiSkillBatchEnv):
    """`ManiSkillBatchEnv` with the lean per-step path; built, reset and rendered as ManiSkill does."""

    def __init__(self, task: str, num_envs: int, settings, **kwargs):
        check_version()
        settings = settings if isinstance(settings, ResolvedEnv) else ResolvedEnv.model_validate(settings)
        if not lean_covers(task, settings.control_mode):
            raise LeanStepperError(f"the lean stepper covers {', '.join(LEAN_TASKS)} under "
                                   f"{', '.join(LEAN_CONTROL_MODES)}, not {task} under {settings.control_mode}: set "
                                   "env.stepper: maniskill")
        super().__init__(task, num_envs, settings, **kwargs)
        self.readout = READOUTS.get(task)
        self._drives: list[_Drive | None] = [None] * num_envs
        self._effort_law: tuple[np.ndarray, ...] | None = None  # stiffness, damping, force limit, target order
        # Steps of each slot's episode (truncation). Lean steps leave ManiSkill's own step counter and controller
        # fields as the last reset set them: nothing reads those before the next reset (or a ManiSkill step) sets
        # them again.
        self._elapsed = np.zeros(num_envs, dtype=np.int64)
        first = self.envs[0].unwrapped
        self.sim_steps = int(first._sim_steps_per_control)
        from mani_skill.envs.sapien_env import BaseEnv

        hooks = ("_before_control_step", "_after_control_step", "_before_simulation_step", "_after_simulation_step")
        for hook in hooks:
            if getattr(type(first), hook) is not getattr(BaseEnv, hook):
                raise LeanStepperError(f"{task} overrides BaseEnv.{hook}, which the lean stepper does not call: "
                                       "set env.stepper: maniskill")

    def _reset_slot(self, index: int, seed: int) -> np.ndarray:
        observation = super()._reset_slot(index, seed)
        self._elapsed[index] = 0
        if self._drives[index] is None:  # the controller's joints belong to the scene, which resets keep
            drive = _Drive(self.envs[index].unwrapped)
            if self._drives[0] is not None and not self._drives[0].same_law(drive):
                raise LeanStepperError(f"slot {index} of {self.task} has another controller law than slot 0")
            self._drives[index] = drive
        return observation

    def _control(self, actions: np.ndarray) -> np.ndarray:
        """Every slot's drive targets from its action (one batched computation: slots are independent scenes),
        set on its joints, then each slot's substeps; the targets, (num_envs, dof)."""
        qpos = np.stack([self._sapien_handles(index)[0].qpos for index in range(self.num_envs)])
        first = self._drives[0]
        assert first is not None  # every slot's drive is built at its reset, before any step
        targets = first.targets(actions, qpos, [drive.end_effector if drive else None for drive in self._drives])
        for index in range(self.num_envs):
            drive = self._drives[index]
            assert drive is not None
            for joint, target in zip(drive.joints, targets[index].tolist()):
                joint.set_drive_target(target)
            self._simulate(self.envs[index].unwrapped.scene.px)
        self._elapsed += 1
        return targets

    def _simulate(self, px) -> None:
        """One control step's substeps (ManiSkill's loop, whose agent and task hooks do nothing here)."""
        for _ in range(self.sim_steps):
            px.step()

    def _reads(self) -> dict[str, np.ndarray]:
        """Every slot's SAPIEN state the observation and reward read, as (num_envs, k) arrays (float32 as SAPIEN
        gives them; PokeCube's contact impulses float64, as ManiSkill sums them)."""
        reads: dict[str, list] = {}
        for index in range(self.num_envs):
            articulation, _, entity, _, goal = self._sapien_handles(index)
            tcp, pose = self._tcp(index).entity_pose, entity.pose
            values = {"qpos": articulation.qpos, "qvel": articulation.qvel, "tcp_p": tcp.p, "tcp_q": tcp.q,
                      "goal_p": goal.pose.p, "obj_p": pose.p, "obj_q": pose.q}
            if self.task == "PokeCube-v1":
                values.update(self._poke_reads(index))
            for key, value in values.items():
                reads.setdefault(key, []).append(value)
        return {key: np.stack(values) for key, values in reads.items()}

    def _poke_reads(self, index: int) -> dict[str, np.ndarray]:
        """PokeCube's extra state: the peg's pose, the fingers' poses, and each finger's total contact impulse on
        the peg (ManiSkill's sapien_utils.get_pairwise_contact_impulse, over one get_contacts() for both)."""
        from mani_skill.utils import sapien_utils

        env = self.envs[index].unwrapped
        peg = env.peg._objs[0].pose
        finger1, finger2 = env.agent.finger1_link, env.agent.finger2_link
        contacts = env.scene.px.get_contacts()
        peg_entity = env.peg._bodies[0].entity
        impulses = [sapien_utils.get_pairwise_contact_impulse(contacts, finger._bodies[0].entity, peg_entity)
                    for finger in (finger1, finger2)]
        return {"peg_p": peg.p, "peg_q": peg.q, "finger1_q": finger1._objs[0].entity_pose.q,
                "finger2_q": finger2._objs[0].entity_pose.q, "impulse_left": impulses[0],
                "impulse_right": impulses[1]}

    def _tcp(self, index: int):
        env = self.envs[index].unwrapped
        return env.agent.tcp._objs[0]

    def step(self, actions: np.ndarray):
        count = self.num_envs
        actions = np.asarray(actions).astype(F32)
        targets = self._control(actions)
        reads = self._reads()
        first = self.envs[0].unwrapped
        if self.task == "PokeCube-v1":
            extras, reward32, success = _poke_cube(reads, first)
            observations = np.concatenate([reads["qpos"], reads["qvel"], extras], axis=1).astype(np.float64)
        else:
            observations = np.concatenate([reads[key] for key in ("qpos", "qvel", "tcp_p", "tcp_q", "goal_p",
                                                                   "obj_p", "obj_q")], axis=1).astype(np.float64)
            assert self.readout is not None  # lean_covers: every task but PokeCube-v1 has a READOUTS entry
            reward32, success = self.readout(reads, float(first.cube_half_size), float(first.goal_radius))
        rewards = reward32.astype(np.float64)
        terminated = success.copy()
        truncated = self._elapsed >= self.max_episode_steps
        info = {"success": success}
        if self.record_effort:
            self._effort(info, targets, reads)
        else:
            info["speed"] = np.zeros(count)  # as ManiSkillBatchEnv: speeds are read only where effort is
        finals: dict[int, np.ndarray] = {}
        if self.autoreset:
            for index in np.flatnonzero(terminated | truncated):
                finals[int(index)] = observations[index].copy()
                observations[index] = self._next_episode(int(index))
        if finals:
            info["final_obs"] = self._final_observations(observations, finals)
        return observations, rewards, terminated, truncated, info

    def _effort(self, info: dict, targets: np.ndarray, reads: dict[str, np.ndarray]) -> None:
        """The effort diagnostics ManiSkillBatchEnv records, from the targets just set (the same float32 values a
        drive reads back) and the state the readout read after the substeps: the same arithmetic, all slots at
        once where it is elementwise (torque), slot by slot where ManiSkillBatchEnv takes a numpy norm."""
        if self._effort_law is None:  # every slot was reset (built) before its first step
            gains = zip(*(self._drive_torque_gains(index) for index in range(self.num_envs)))
            drive = self._drives[0]
            assert drive is not None  # built at slot 0's reset
            position = {joint.name: k for k, joint in enumerate(drive.joints)}
            order = np.array([position[joint.name] for joint in self._sapien_handles(0)[1]])  # identity for Panda
            self._effort_law = (*(np.stack(columns) for columns in gains), order)
        stiffness, damping, limit, order = self._effort_law
        qvel = reads["qvel"].astype(np.float64)
        error = targets[:, order].astype(np.float64) - reads["qpos"]
        speed, distance = np.zeros(self.num_envs), np.full(self.num_envs, np.nan)
        for index in range(self.num_envs):
            _, _, entity, body, goal = self._sapien_handles(index)
            speed[index] = np.nan if body is None else float(np.linalg.norm(body.linear_velocity))
            if entity is not None and goal is not None:
                distance[index] = float(np.linalg.norm(reads["obj_p"][index, :2] - reads["goal_p"][index, :2]))
        info["speed"], info["torque"] = speed, np.clip(stiffness * error - damping * qvel, -limit, limit)
        info["joint_velocity"], info["position"], info["velocity"] = qvel, distance, speed
