"""Environment factory: a task id from the spec -> a batch env (see `base.BatchEnv`)."""

from __future__ import annotations

from typing import Any

from pgsim.schema.registry import GYM_PREFIX, MANISKILL_PREFIX, TASKS, default_stepper, task_info
from pgsim.schema.spec import ResolvedEnv


def make_env(task: str, env_settings: ResolvedEnv | dict[str, Any], *, num_envs: int, base_seed: int = 0,
             autoreset: bool = True, physics: dict[str, float] | None = None, render_size: int | None = None,
             render_meshes: str | None = None, stepper: str | None = None):
    """`env_settings`: the cell identity's resolved env (validated here, so a worker never reads a raw dict);
    `render_meshes`: the robot meshes frames are drawn with, as a cell id holds them ("full", "light:<digest>";
    ManiSkill only: the toy's renderer has no meshes); `stepper`: what steps a ManiSkill task ("lean" or
    "maniskill", a cell's runtime; None: lean where it covers the task and controller)."""
    settings = env_settings if isinstance(env_settings, ResolvedEnv) else ResolvedEnv.model_validate(env_settings)
    info = task_info(task)
    kind = info.kind if info else None
    if kind == "toy":
        from pgsim.workers.envs.point_mass import PointMass1D

        return PointMass1D(num_envs, settings.max_episode_steps, base_seed=base_seed, autoreset=autoreset,
                           render_size=render_size)
    if kind == "maniskill":
        from pgsim.workers.envs.maniskill import ManiSkillBatchEnv

        name = task.removeprefix(MANISKILL_PREFIX)
        env_class: type[ManiSkillBatchEnv] = ManiSkillBatchEnv
        if (stepper or default_stepper(name, settings.control_mode)) == "lean":  # workers/envs/lean.py
            from pgsim.workers.envs.lean import LeanManiSkillBatchEnv

            env_class = LeanManiSkillBatchEnv
        return env_class(name, num_envs, settings, base_seed=base_seed,
                         autoreset=autoreset, physics=physics, render_size=render_size,
                         render_meshes=render_meshes)
    if kind == "gym":
        from pgsim.workers.envs.gym_adapter import GymBatchEnv

        return GymBatchEnv(task.removeprefix(GYM_PREFIX), num_envs, settings.max_episode_steps, base_seed=base_seed,
                           autoreset=autoreset)
    raise ValueError(f"no worker builds task {task!r}; known tasks: {', '.join(TASKS)}")
