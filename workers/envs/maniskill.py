"""ManiSkill3 tasks as a batch env, with the physics shift families applied to the manipulated object.

CPU simulation: one ManiSkill env per slot (its CPU backend runs one scene per env), stepped in a loop. Scenes are
built once (`reconfiguration_freq=0`): a reset only re-initialises the episode, from an explicit seed, so resets
cost milliseconds instead of the ~0.2 s a scene rebuild costs. Only the `geometry` family changes the scene, and it
does so by building the env with a different object size.

Physics variants (keys of a replay variant; each family changes one channel, the rest stay nominal):
  friction_proxy  linear_damping, angular_damping   sliding resistance through the object's body damping, which
                                                    leaves every PhysX material untouched
  true_friction   static_friction, dynamic_friction a fresh PhysX material on the object's collision shapes only
                                                    (ManiSkill's default material is shared by the whole scene)
  restitution     restitution, bounce_threshold     a fresh material with that restitution; the scene's bounce
                                                    threshold (2 m/s by default, below which PhysX ignores
                                                    restitution) is lowered so that the shift acts
  geometry        size_scale                        the object's half-size scaled; the scene is rebuilt for it
"""

from __future__ import annotations

import gc
from typing import Any

import numpy as np

from pgsim.schema.registry import PHYSICS_KEYS, SCENE_KEYS
from pgsim.schema.spec import ResolvedEnv
from pgsim.workers.envs.base import SlotLoop
from pgsim.workers.envs.light_meshes import use_light_meshes, wants_light_meshes

# The object whose contact physics a family perturbs: the cube in all three tasks (PokeCube's peg is the tool).
OBJECT_ATTRIBUTE = {"PushCube-v1": "obj", "PullCube-v1": "obj", "PokeCube-v1": "cube"}

_RENDERER_KEPT: list = []
_HEAP_FROZEN: list = []


def _keep_renderer() -> None:
    """Hold one render system for the life of the process. SAPIEN frees its CPU renderer (lavapipe) with the
    last scene that renders, and the next env's first frame then builds it again: ~8 s of CPU per replay cell
    that renders, more than the cell's whole simulation (benchmarks/audit_speed.py)."""
    if not _RENDERER_KEPT:
        import sapien

        _RENDERER_KEPT.append(sapien.render.RenderSystem(sapien.Device("cpu")))


def _freeze_import_heap() -> None:
    """Once per process, before its first ManiSkill env: move every object alive now (the imported torch, Ray,
    SAPIEN and ManiSkill modules, ~340k objects) to the garbage collector's permanent generation. ManiSkill runs a
    full gc.collect() whenever it builds a scene, and walking that heap cost ~0.2 s a scene: 0.8 of the 0.9 s
    that building a replay's four slots took. Objects made later (every cell's envs) are collected as before; the
    frozen ones are module state that lives as long as the process anyway."""
    if not _HEAP_FROZEN:
        gc.collect()
        gc.freeze()
        _HEAP_FROZEN.append(True)


def _to_numpy(value) -> np.ndarray:
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    return np.asarray(value)


class ManiSkillBatchEnv(SlotLoop):
    plausible_speed = None

    def __init__(self, task: str, num_envs: int, settings: ResolvedEnv | dict[str, Any], base_seed: int = 0,
                 autoreset: bool = True, physics: dict[str, float] | None = None, render_size: int | None = None,
                 record_effort: bool | None = None, render_meshes: str | None = None):
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401 - registers the tasks

        settings = settings if isinstance(settings, ResolvedEnv) else ResolvedEnv.model_validate(settings)
        self.task = task
        self.num_envs = num_envs
        self.max_episode_steps = settings.max_episode_steps
        self.base_seed = base_seed
        self.autoreset = autoreset
        # Effort proxies cost four extra simulator reads per step; replay needs them, training does not.
        self.record_effort = (not autoreset) if record_effort is None else record_effort
        self.physics = {key: value for key, value in (physics or {}).items() if key in PHYSICS_KEYS}
        # settings.sim_backend is "cpu" or unset: the spec refuses the GPU backends this worker cannot drive
        sim_config: dict[str, Any] = {}
        if "bounce_threshold" in self.physics:
            sim_config = {"scene_config": {"bounce_threshold": float(self.physics["bounce_threshold"])}}
        render_options: dict[str, Any] = {} if render_size is None else {
            "render_mode": "rgb_array", "human_render_camera_configs": {"width": render_size, "height": render_size}}
        if render_size is not None:
            _keep_renderer()
        self.light_meshes = render_size is not None and wants_light_meshes(render_meshes)
        _freeze_import_heap()
        # gymnasium wrappers around ManiSkill's BaseEnv: the task attributes read below and through `.unwrapped`
        # (agent, scene, cube_half_size, goal_radius, ...) are ManiSkill's, which gymnasium's Env type does not know
        self.envs: list[Any] = []
        for _ in range(num_envs):
            env: Any = gym.make(task, num_envs=1, obs_mode="state", control_mode=settings.control_mode,
                                reward_mode=settings.reward_mode, sim_backend="cpu", render_backend="cpu",
                                max_episode_steps=self.max_episode_steps, reconfiguration_freq=0,
                                sim_config=sim_config, **render_options)
            if "size_scale" in self.physics:
                # Read by the task's _load_scene and _initialize_episode; set before the first (building) reset.
                env.unwrapped.cube_half_size = type(env.unwrapped).cube_half_size * float(self.physics["size_scale"])
            self.envs.append(env)
        space = self.envs[0].action_space
        self.act_dim = int(np.prod(space.shape))
        self.action_low = np.broadcast_to(space.low, (self.act_dim,)).astype(np.float64)
        self.action_high = np.broadcast_to(space.high, (self.act_dim,)).astype(np.float64)
        self.obs_dim = int(np.prod(self.envs[0].observation_space.shape[-1:]))
        self.episode_counts = np.zeros(num_envs, dtype=np.int64)
        self.episode_seeds = np.zeros(num_envs, dtype=np.int64)
        self._physics_applied = [False] * num_envs
        self._drive_gains: list[tuple | None] = [None] * num_envs
        self._handles: list[tuple | None] = [None] * num_envs
        self._lit_scenes: list[Any] = [None] * num_envs  # the scene each slot's light meshes were put into

    # -- physics --------------------------------------------------------------------------------------------
    def set_physics(self, physics: dict[str, float]) -> None:
        """New damping / material values for the built scene, applied at each slot's next reset."""
        scene = {key: value for key, value in physics.items() if key in SCENE_KEYS}
        if scene != {key: value for key, value in self.physics.items() if key in SCENE_KEYS}:
            raise ValueError(f"{scene} changes the scene itself: build a new env for it")
        self.physics = {key: value for key, value in physics.items() if key in PHYSICS_KEYS}
        self._physics_applied = [False] * self.num_envs

    def _object(self, index: int):
        """The manipulated object, or None for a task whose object this worker does not know."""
        env = self.envs[index].unwrapped
        for name in (OBJECT_ATTRIBUTE.get(self.task), "obj", "cube"):
            if name and hasattr(env, name):
                return getattr(env, name)
        return None

    def _apply_physics(self, index: int) -> None:
        import sapien

        actor = self._object(index)
        if actor is None:
            raise ValueError(f"{self.task}: physics families need the manipulated object, which this worker does "
                             "not know for this task")
        wants_material = any(key in self.physics for key in ("static_friction", "dynamic_friction", "restitution"))
        for entity in actor._objs:
            body = entity.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)
            if body is None:
                continue
            if "linear_damping" in self.physics:
                body.linear_damping = float(self.physics["linear_damping"])
            if "angular_damping" in self.physics:
                body.angular_damping = float(self.physics["angular_damping"])
            if wants_material:
                for shape in body.collision_shapes:
                    current = shape.physical_material
                    material = sapien.physx.PhysxMaterial(
                        float(self.physics.get("static_friction", current.static_friction)),
                        float(self.physics.get("dynamic_friction", current.dynamic_friction)),
                        float(self.physics.get("restitution", current.restitution)))
                    shape.physical_material = material
        self._physics_applied[index] = True

    def _sapien_handles(self, index: int) -> tuple:
        """The slot's SAPIEN objects behind ManiSkill's batched wrappers: robot articulation and its active joints,
        the object's entity and rigid body, the goal entity. Reading these directly returns numpy without
        ManiSkill's per-call tensor conversions (about 70 us per slot step saved). Looked up again after every
        reset, so they can never outlive a scene."""
        handles = self._handles[index]
        if handles is None:
            import sapien

            env = self.envs[index].unwrapped
            articulation = env.agent.robot._objs[0]
            target, goal = self._object(index), getattr(env, "goal_region", None)
            entity = None if target is None else target._objs[0]
            body = None if entity is None else entity.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)
            handles = (articulation, articulation.active_joints, entity, body, None if goal is None else goal._objs[0])
            self._handles[index] = handles
        return handles

    def _drive_torque_gains(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A slot's (stiffness, damping, force limit) per active joint, read from its drives once."""
        gains = self._drive_gains[index]
        if gains is None:
            joints = self._sapien_handles(index)[1]
            gains = tuple(np.array([float(getattr(joint, name)) for joint in joints])
                          for name in ("stiffness", "damping", "force_limit"))
            self._drive_gains[index] = gains
        return gains

    def _drive_torque(self, index: int, articulation, joints, qvel: np.ndarray) -> np.ndarray:
        """Joint torques the PD drives apply: clip(K (q_target - q) - D qdot, +-force_limit).

        The articulation's own `qf` stays zero under drive control in SAPIEN, so the effort proxies |tau| and
        |tau * qdot| are computed from the drive law with each joint's stiffness, damping and force limit.
        """
        stiffness, damping, limit = self._drive_torque_gains(index)
        targets = np.array([joint.drive_target[0] for joint in joints], dtype=np.float64)
        error = targets - articulation.qpos
        return np.clip(stiffness * error - damping * qvel, -limit, limit)

    # -- batch env interface ----------------------------------------------------------------------------------
    def _reset_slot(self, index: int, seed: int) -> np.ndarray:
        self.episode_seeds[index] = seed
        self._handles[index] = None
        observation, _ = self.envs[index].reset(seed=int(seed))
        if self.physics and not self._physics_applied[index]:
            self._apply_physics(index)  # materials and damping persist across resets (the scene is not rebuilt)
        return _to_numpy(observation).reshape(-1).astype(np.float64)

    def step(self, actions: np.ndarray):
        count = self.num_envs
        observations = np.zeros((count, self.obs_dim))
        rewards, terminated, truncated = np.zeros(count), np.zeros(count, bool), np.zeros(count, bool)
        success, speed, distance = np.zeros(count, bool), np.zeros(count), np.full(count, np.nan)
        torque, joint_velocity = [], []
        finals: dict[int, np.ndarray] = {}
        for index, env in enumerate(self.envs):
            observation, reward, term, trunc, info = env.step(actions[index].astype(np.float32))
            if self.record_effort:
                articulation, joints, entity, body, goal = self._sapien_handles(index)
                qvel = articulation.qvel.astype(np.float64)
                torque.append(self._drive_torque(index, articulation, joints, qvel))
                joint_velocity.append(qvel)
                speed[index] = np.nan if body is None else float(np.linalg.norm(body.linear_velocity))
                if entity is not None and goal is not None:
                    distance[index] = float(np.linalg.norm(entity.pose.p[:2] - goal.pose.p[:2]))
            # one-element tensors (numpy arrays on other backends): .item() reads them without a conversion
            success[index] = info["success"].item()
            observation = _to_numpy(observation).reshape(-1)
            rewards[index] = reward.item()
            terminated[index] = term.item()
            truncated[index] = trunc.item()
            if self.autoreset and (terminated[index] or truncated[index]):
                finals[index] = observation
                observation = self._next_episode(index)
            observations[index] = observation
        info = {"success": success, "speed": speed}
        if self.record_effort:
            info["torque"], info["joint_velocity"] = np.stack(torque), np.stack(joint_velocity)
            info["position"], info["velocity"] = distance, speed
        if finals:
            info["final_obs"] = self._final_observations(observations, finals)
        return observations, rewards, terminated, truncated, info

    def render_frames(self) -> np.ndarray:
        """One RGB frame per slot, shape (num_envs, size, size, 3), uint8."""
        return self.render_slots(range(self.num_envs))

    def render_slots(self, slots) -> np.ndarray:
        """The frames of some slots, (len(slots), size, size, 3) uint8: each slot renders alone, so a training
        reward that needs a few slots' frames (workers/visual_reward.py) pays for those only."""
        frames = []
        for index in slots:
            env = self.envs[int(index)]
            if self.light_meshes and self._lit_scenes[int(index)] is not env.unwrapped.scene:
                use_light_meshes(env.unwrapped)  # once per built scene (a rebuilt one has the full meshes again)
                self._lit_scenes[int(index)] = env.unwrapped.scene
            frames.append(_to_numpy(env.render()))
        return np.stack([frame.reshape(-1, *frame.shape[-3:])[0] for frame in frames])
