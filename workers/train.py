"""PPO for continuous actions (CleanRL `ppo_continuous_action`, with ManiSkill's truncation bootstrap) trained on
the shaped return of the paper's eq. (1): per step r_t - lambda * c(a_t) (lambda * c(a_t) / T under the method's
cost_scale episode_mean; c a custom method's own term for method custom).

`train_segment` reads top to bottom: setup (or resume) -> rollout -> GAE -> update -> log -> checkpoint. It trains
one segment of a run, from one checkpoint boundary to the next (`ppo.checkpoint_every` env steps). Everything a
segment starts from is either carried in the resume state (weights, Adam moments and step counts, the PPO iteration)
or derived from (seed, segment index) alone (the env seeds, the exploration-noise and minibatch generators), and
every env is fresh at a boundary: a segment computes the same bytes whether the run got there a minute ago in
another cell, a day ago in another study, or after a kill. The schedule (constant learning rate, fixed batch) never
looks at the total budget, so a run's 65k checkpoint is the same whichever larger budget it goes on to.
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from pgsim.schema.spec import PPOConfig, ResolvedMethod
from pgsim.workers.costs import step_cost
from pgsim.workers.envs.action_channel import ActionChannel
from pgsim.workers.envs.base import BatchEnv, RewardTerm, episode_seed


def layer_init(layer: nn.Linear, std: float = np.sqrt(2), bias_const: float = 0.0) -> nn.Linear:
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 64, init_log_std: float = 0.0):
        super().__init__()
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, 1), std=1.0),
        )
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(obs_dim, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, act_dim), std=0.01),
        )
        self.actor_logstd = nn.Parameter(torch.full((1, act_dim), float(init_log_std)))

    def gaussian_terms(self, x: torch.Tensor, action: torch.Tensor):
        """(log-prob of `action`, entropy, value) with the Normal distribution's formulas written out: building a
        `torch.distributions.Normal` per minibatch (argument checks included) was ~20% of its forward pass."""
        mean = self.actor_mean(x)
        log_std = self.actor_logstd.expand_as(mean)
        log_prob = -((action - mean) ** 2) / (2 * torch.exp(2 * log_std)) - log_std - LOG_SQRT_2PI
        entropy = (0.5 + LOG_SQRT_2PI + log_std).sum(1)
        return log_prob.sum(1), entropy, self.critic(x)

    def numpy_policy(self) -> NumpyPolicy:
        """A numpy snapshot of the current weights for stepping environments (see NumpyPolicy)."""
        return NumpyPolicy(self)


LOG_SQRT_2PI = 0.5 * float(np.log(2 * np.pi))


class NumpyPolicy:
    """The actor and critic as float32 numpy matrices, for the per-step forward passes of rollouts.

    A rollout evaluates the networks on a handful of observations at a time, where torch's per-operator dispatch
    costs more than the arithmetic (about 0.45 ms per batch of 16 against 0.14 ms here). Training takes a new
    snapshot after every update; the update itself (batched, with gradients) stays in torch.
    """

    def __init__(self, agent: Agent):
        def layers(sequential: nn.Sequential) -> list[tuple[np.ndarray, np.ndarray]]:
            return [(module.weight.detach().numpy().T.copy(), module.bias.detach().numpy().copy())
                    for module in sequential if isinstance(module, nn.Linear)]

        self.actor, self.critic = layers(agent.actor_mean), layers(agent.critic)
        self.log_std = agent.actor_logstd.detach().numpy().reshape(-1).copy()
        self.std = np.exp(self.log_std)

    @staticmethod
    def _forward(net: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray) -> np.ndarray:
        for weight, bias in net[:-1]:
            x = np.tanh(x @ weight + bias)
        weight, bias = net[-1]
        return x @ weight + bias

    def mean(self, obs: np.ndarray, width: int | None = None) -> np.ndarray:
        """The actor's mean action; `width`: evaluate in blocks of exactly that many rows (the last zero-padded).

        OpenBLAS's sgemm rounds a row differently at batch widths 1, 2-3 and 4+ (a last-bit action difference that
        contact-rich episodes grow to ~1e-3 of return), but within one width a row's result depends on that row
        alone. A replay passes a width fixed by its identity, so its rows do not depend on how many slots step
        beside them."""
        obs = np.asarray(obs, dtype=np.float32)
        if width is None or len(obs) == width:
            return self._forward(self.actor, obs)
        missing = -len(obs) % width
        padded = np.concatenate([obs, np.zeros((missing, obs.shape[1]), dtype=np.float32)]) if missing else obs
        blocks = [self._forward(self.actor, padded[start:start + width]) for start in range(0, len(padded), width)]
        return np.concatenate(blocks)[:len(obs)]

    def value(self, obs: np.ndarray) -> np.ndarray:
        return self._forward(self.critic, np.asarray(obs, dtype=np.float32))[:, 0]

    def sample(self, obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(action, log-prob, value) for a batch of observations; actions drawn from N(mean, std) with `rng`."""
        obs = np.asarray(obs, dtype=np.float32)
        mean = self._forward(self.actor, obs)
        noise = rng.standard_normal(mean.shape, dtype=np.float32)
        action = mean + self.std * noise
        log_prob = (-0.5 * noise ** 2 - self.log_std - np.float32(LOG_SQRT_2PI)).sum(1)
        return action, log_prob, self._forward(self.critic, obs)[:, 0]


def compute_gae(rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, next_value: np.ndarray,
                next_done: np.ndarray, gamma: float, gae_lambda: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalized advantage estimation over a rollout, arrays of shape (num_steps, num_envs).

    `dones[t]` marks that the observation at step t starts a new episode (CleanRL convention); truncated
    episodes have already had gamma * V(final_obs) folded into their last reward. Returns (advantages, returns).
    """
    num_steps = rewards.shape[0]
    advantages = np.zeros_like(rewards)
    last_gae = np.zeros_like(next_value)
    for t in reversed(range(num_steps)):
        if t == num_steps - 1:
            next_non_terminal, next_values = 1.0 - next_done, next_value
        else:
            next_non_terminal, next_values = 1.0 - dones[t + 1], values[t + 1]
        delta = rewards[t] + gamma * next_values * next_non_terminal - values[t]
        last_gae = delta + gamma * gae_lambda * next_non_terminal * last_gae
        advantages[t] = last_gae
    return advantages, advantages + values


def checkpoint_bytes(agent: Agent, meta: dict[str, Any]) -> bytes:
    buffer = io.BytesIO()
    torch.save({"state_dict": agent.state_dict(), "meta": meta}, buffer)
    return buffer.getvalue()


def load_checkpoint(data: bytes) -> Agent:
    blob = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    meta = blob["meta"]
    agent = Agent(meta["obs_dim"], meta["act_dim"], meta["hidden_size"], 0.0)
    agent.load_state_dict(blob["state_dict"])
    agent.eval()
    return agent


@dataclass(frozen=True)
class ResumeState:
    """What the next segment of a run starts from, beyond what (seed, segment) determine: the weights, the whole
    Adam state, and the step and iteration counters. Saved with torch.save and loaded with weights_only=True."""

    agent: dict[str, Any]
    optimizer: dict[str, Any]
    meta: dict[str, Any]
    step: int
    iteration: int

    def to_bytes(self) -> bytes:
        buffer = io.BytesIO()
        torch.save({"agent": self.agent, "optimizer": self.optimizer, "meta": self.meta, "step": self.step,
                    "iteration": self.iteration}, buffer)
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> ResumeState:
        blob = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
        missing = {"agent", "optimizer", "meta", "step", "iteration"} - set(blob)
        if missing:
            raise ValueError(f"resume state lacks {', '.join(sorted(missing))}")
        return cls(blob["agent"], blob["optimizer"], blob["meta"], int(blob["step"]), int(blob["iteration"]))


def segment_index(start_step: int, ppo: PPOConfig) -> int:
    return start_step // ppo.checkpoint_every


def segment_seed(seed: int, segment: int, stream: str) -> int:
    """The seed of one random stream of one segment. Segment 0 uses the run's seed itself (as an unsegmented run
    did); later ones a hash of (seed, stream, segment), so no segment repeats another's draws."""
    return seed if segment == 0 else episode_seed(seed, stream, segment)


def env_base_seed(seed: int, start_step: int, ppo: PPOConfig) -> int:
    """The base seed of the fresh envs of the segment that starts at `start_step`."""
    return segment_seed(seed, segment_index(start_step, ppo), "env")


@dataclass
class SegmentOutput:
    checkpoint: bytes  # the policy weights, for replay (load_checkpoint)
    resume: bytes  # ResumeState.to_bytes(), for the next segment


def train_segment(env: BatchEnv, ppo: PPOConfig, method: ResolvedMethod, seed: int, start_step: int,
                  resume: ResumeState | None, on_iteration: Callable[[dict[str, Any]], None],
                  reward_term: RewardTerm | None = None) -> SegmentOutput:
    """Train one segment of a run: from `start_step` (where `resume` left it; None at step 0) for
    `ppo.checkpoint_every` env steps. `env` must be fresh, built with base seed
    `env_base_seed(seed, start_step, ppo)`. A visual method needs `reward_term` (workers/visual_reward.py
    VisualReward over the same env): its per-step cost replaces the action cost, times lambda."""
    # -- setup ----------------------------------------------------------------------------------------------
    segment = segment_index(start_step, ppo)
    if (resume is None) != (start_step == 0) or (resume is not None and resume.step != start_step):
        raise ValueError(f"segment at step {start_step} got a resume state for step "
                         f"{None if resume is None else resume.step}")
    torch.set_num_threads(ppo.torch_threads)
    torch.manual_seed(segment_seed(seed, segment, "torch"))  # minibatch order (randperm) and the initial weights
    num_envs, num_steps = ppo.num_envs, ppo.num_steps
    batch_size = ppo.batch_size
    minibatch_size = ppo.minibatch_size
    if method.dr is not None:
        env = ActionChannel(env, scale=tuple(method.dr.scale), noise=method.dr.noise)
    cost_form, cost_lambda = method.cost, method.lambda_
    if (cost_form == "visual") != (reward_term is not None):
        raise ValueError(f"method {method.name!r} (cost {cost_form}) got reward_term={reward_term!r}: a visual "
                         "cost needs one, and only a visual cost takes one")
    cost_of = step_cost(method)  # c(a_t, a_{t-1}, o_t): the action cost, or a custom method's own term
    # eq. (1) read literally: lambda * c(a_t) / T per step sums to lambda * mean_t c(a_t) over a full episode
    horizon = env.max_episode_steps if method.cost_scale == "episode_mean" else None
    low, high = env.action_low, env.action_high
    gamma = ppo.gamma

    rng = np.random.default_rng(segment_seed(seed, segment, "exploration"))  # exploration noise of the rollouts
    agent = Agent(env.obs_dim, env.act_dim, ppo.hidden_size, ppo.init_log_std)
    # fused: one kernel for the whole Adam step (a third of the cost of foreach on these small tensors)
    parameters = list(agent.parameters())
    optimizer = torch.optim.Adam(parameters, lr=ppo.learning_rate, eps=1e-5, fused=True)
    meta = {"obs_dim": env.obs_dim, "act_dim": env.act_dim, "hidden_size": ppo.hidden_size}
    global_step, iteration = start_step, 0
    if resume is not None:
        if resume.meta != meta:
            raise ValueError(f"resume state is for a network {resume.meta}, this run builds {meta}")
        agent.load_state_dict(resume.agent)
        optimizer.load_state_dict(resume.optimizer)
        iteration = resume.iteration
    policy = agent.numpy_policy()

    obs_buf = np.zeros((num_steps, num_envs, env.obs_dim), dtype=np.float32)
    act_buf = np.zeros((num_steps, num_envs, env.act_dim), dtype=np.float32)
    logprob_buf = np.zeros((num_steps, num_envs), dtype=np.float32)
    reward_buf = np.zeros((num_steps, num_envs), dtype=np.float32)
    done_buf = np.zeros((num_steps, num_envs), dtype=np.float32)
    value_buf = np.zeros((num_steps, num_envs), dtype=np.float32)

    next_obs = env.reset()
    if reward_term is not None:
        reward_term.reset()
    next_done = np.zeros(num_envs, dtype=np.float32)
    previous_action = np.zeros((num_envs, env.act_dim))
    first_step = np.ones(num_envs, dtype=bool)
    episode_return = np.zeros(num_envs)
    episode_success = np.zeros(num_envs, dtype=bool)
    end_step = start_step + ppo.checkpoint_every

    while global_step < end_step:
        iteration += 1
        started = time.perf_counter()
        finished_returns: list[float] = []
        finished_successes: list[bool] = []
        # -- rollout ----------------------------------------------------------------------------------------
        for step in range(num_steps):
            global_step += num_envs
            obs_buf[step] = next_obs
            done_buf[step] = next_done
            action, logprob, value = policy.sample(next_obs, rng)
            act_buf[step] = action
            logprob_buf[step] = logprob
            value_buf[step] = value
            commanded = np.clip(action.astype(np.float64), low, high)
            previous_action[first_step] = commanded[first_step]
            cost = cost_of(commanded, previous_action, next_obs)
            next_obs, reward, terminated, truncated, info = env.step(commanded)
            if reward_term is not None:
                cost = reward_term.step(terminated | truncated)
            if horizon is not None:
                cost = cost / horizon
            shaped = reward - cost_lambda * cost
            done = terminated | truncated
            episode_return += reward
            episode_success |= info["success"]
            if truncated.any():
                # ManiSkill's PPO: a time-limit is not a terminal state, so bootstrap the final observation.
                bootstrap = truncated & ~terminated
                shaped = shaped + gamma * policy.value(info["final_obs"]) * bootstrap
            reward_buf[step] = shaped
            previous_action = commanded
            first_step = done.copy()
            for index in np.flatnonzero(done):
                finished_returns.append(float(episode_return[index]))
                finished_successes.append(bool(episode_success[index]))
            episode_return[done] = 0.0
            episode_success[done] = False
            next_done = done.astype(np.float32)

        # -- GAE ----------------------------------------------------------------------------------------------
        # The last rollout of a segment bootstraps its unfinished episodes from V(next_obs) like any other: the
        # boundary truncates them, and the next segment starts every env afresh.
        next_value = policy.value(next_obs)
        advantages, returns = compute_gae(reward_buf, value_buf, done_buf, next_value, next_done, gamma,
                                          ppo.gae_lambda)

        # -- update -------------------------------------------------------------------------------------------
        b_obs = torch.as_tensor(obs_buf.reshape(batch_size, -1))
        b_actions = torch.as_tensor(act_buf.reshape(batch_size, -1))
        b_logprobs = torch.as_tensor(logprob_buf.reshape(-1))
        b_advantages = torch.as_tensor(advantages.reshape(-1), dtype=torch.float32)
        b_returns = torch.as_tensor(returns.reshape(-1), dtype=torch.float32)
        clipped, approx_kl = torch.zeros(()), torch.zeros(())
        for _ in range(ppo.update_epochs):
            order = torch.randperm(batch_size)
            for start in range(0, batch_size, minibatch_size):
                batch_index = order[start:start + minibatch_size]
                new_logprob, entropy, new_value = agent.gaussian_terms(b_obs[batch_index], b_actions[batch_index])
                log_ratio = new_logprob - b_logprobs[batch_index]
                ratio = log_ratio.exp()
                with torch.no_grad():
                    approx_kl = ((ratio - 1) - log_ratio).mean()
                    clipped += ((ratio - 1.0).abs() > ppo.clip_coef).sum()
                mb_adv = b_advantages[batch_index]
                mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                pg_loss = torch.max(-mb_adv * ratio,
                                    -mb_adv * torch.clamp(ratio, 1 - ppo.clip_coef, 1 + ppo.clip_coef)).mean()
                v_loss = 0.5 * ((new_value.view(-1) - b_returns[batch_index]) ** 2).mean()
                entropy_loss = entropy.mean()
                loss = pg_loss - ppo.ent_coef * entropy_loss + ppo.vf_coef * v_loss
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(parameters, ppo.max_grad_norm)
                optimizer.step()
        policy = agent.numpy_policy()

        # -- log ----------------------------------------------------------------------------------------------
        on_iteration({
            "iteration": iteration, "step": global_step,
            "episode_return": float(np.mean(finished_returns)) if finished_returns else None,
            "success_rate": float(np.mean(finished_successes)) if finished_successes else None,
            "policy_loss": float(pg_loss.item()), "value_loss": float(v_loss.item()),
            "entropy": float(entropy_loss.item()), "approx_kl": float(approx_kl.item()),
            "clip_fraction": float(clipped.item()) / (ppo.update_epochs * batch_size),
            "steps_per_s": batch_size / (time.perf_counter() - started),
            **(reward_term.log() if reward_term is not None else {}),
        })

    # -- checkpoint -----------------------------------------------------------------------------------------------
    state = ResumeState(agent.state_dict(), optimizer.state_dict(), meta, global_step, iteration)
    return SegmentOutput(checkpoint_bytes(agent, meta), state.to_bytes())


def train_run(build_env: Callable[[int], Any], ppo: PPOConfig | dict[str, Any], method: ResolvedMethod | dict[str, Any],
              seed: int, budgets: list[int], on_checkpoint: Callable[[int, bytes], None],
              on_iteration: Callable[[dict[str, Any]], None]) -> None:
    """A whole run in this process, segment by segment exactly as the train cells run it (for scripts and
    benchmarks): `build_env(base_seed)` returns a fresh env; `on_checkpoint(budget, bytes)` at each budget."""
    ppo = ppo if isinstance(ppo, PPOConfig) else PPOConfig.model_validate(ppo)
    method = method if isinstance(method, ResolvedMethod) else ResolvedMethod.model_validate(method)
    resume = None
    for start in range(0, max(budgets), ppo.checkpoint_every):
        env = build_env(env_base_seed(seed, start, ppo))
        try:
            output = train_segment(env, ppo, method, seed, start, resume, on_iteration)
        finally:
            getattr(env, "close", lambda: None)()
        resume = ResumeState.from_bytes(output.resume)
        if resume.step in budgets:
            on_checkpoint(resume.step, output.checkpoint)
