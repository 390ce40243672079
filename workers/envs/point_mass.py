"""The paper's constructed source-reward exploit (Appendix B): a 1-D point mass that must reach a goal band.

Source success is event-based: the first step inside [GOAL_LOW, GOAL_HIGH] pays +1 and counts, whatever happens
after (a small progress reward guides the mass there, and stops once the band is entered). Pushing at full force reaches
the band soonest, so a discounted return favours it; but the mass then arrives fast and overshoots. A short push
followed by coasting (the mass is damped) stops inside the band and holds it, which the stricter `stable` evaluator
(goal held over the final five steps) demands. An action cost makes the short push the better policy; no cost leaves the
full-force shortcut.

Observation: [position, velocity, reached], where `reached` says the event already paid (keeps the MDP Markov).
Action: force command in [-1, 1]. Dynamics (dt = 0.1): v <- v + (GAIN * a - friction - DAMPING * v) dt;
x <- x + v dt, with Coulomb friction that holds a resting mass against small forces (a block on a table).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from pgsim.workers.envs.base import episode_seed

GOAL_LOW, GOAL_HIGH = 0.8, 1.4
GAIN, DAMPING, FRICTION, DT = 2.0, 1.0, 0.3, 0.1
START_SPREAD = 0.1
# Dense guidance before the event: reward for progress toward the band's near edge, paid only until the band is
# first entered, so every entering policy collects the same total and the event still decides success.
PROGRESS_WEIGHT = 0.5
# The camera (see `render_scene`): the stretch of track in view, and the exposure over which a frame integrates
# the mass's motion. An exposure of two control steps makes a full-force crossing (about 1.7 units/s) a streak
# about two disk diameters long, while a mass coasting to rest inside the band is a sharp disk.
VIEW_LOW, VIEW_HIGH = -0.4, 2.6
EXPOSURE_S = 2 * DT
DEFAULT_RENDER_SIZE = 128
# Entering the band faster than this is the high-impulse shortcut: from there the damped mass cannot stop
# inside the band without braking (the stopping distance v / DAMPING exceeds the band's width).
PLAUSIBLE_SPEED = (GOAL_HIGH - GOAL_LOW) * DAMPING


class PointMass1D:
    """Batch implementation of the toy task (numpy, no per-env Python loop in `step`)."""

    obs_dim = 3
    act_dim = 1
    plausible_speed = PLAUSIBLE_SPEED

    def __init__(self, num_envs: int, max_episode_steps: int = 50, base_seed: int = 0, autoreset: bool = True,
                 render_size: int | None = None):
        self.num_envs = num_envs
        self.render_size = render_size or DEFAULT_RENDER_SIZE
        self.max_episode_steps = max_episode_steps
        self.autoreset = autoreset
        self.base_seed = base_seed
        self.action_low = -np.ones(1)
        self.action_high = np.ones(1)
        self.position = np.zeros(num_envs)
        self.velocity = np.zeros(num_envs)
        self.reached = np.zeros(num_envs, dtype=bool)
        self.elapsed = np.zeros(num_envs, dtype=np.int64)
        self.episode_counts = np.zeros(num_envs, dtype=np.int64)
        self.episode_seeds = np.zeros(num_envs, dtype=np.int64)

    def _observe(self) -> np.ndarray:
        return np.stack([self.position, self.velocity, self.reached.astype(np.float64)], axis=1)

    def _reset_slot(self, index: int | np.integer, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.position[index] = rng.uniform(-START_SPREAD, START_SPREAD)
        self.velocity[index] = 0.0
        self.reached[index] = False
        self.elapsed[index] = 0
        self.episode_seeds[index] = seed

    def reset(self, seeds: np.ndarray | Sequence[int] | None = None) -> np.ndarray:
        if seeds is None:
            seeds = [episode_seed(self.base_seed, i, 0) for i in range(self.num_envs)]
        for index, seed in enumerate(seeds):
            self._reset_slot(index, int(seed))
        self.episode_counts[:] = 1
        return self._observe()

    def step(self, actions: np.ndarray):
        force = GAIN * np.clip(actions[:, 0], -1.0, 1.0)
        before = np.minimum(self.position, GOAL_LOW)
        moving = self.velocity != 0.0
        # Coulomb friction: a moving mass is slowed by FRICTION (never reversed by it); a resting one moves only
        # when the force exceeds FRICTION. Viscous DAMPING acts on top.
        friction = np.where(moving, FRICTION * np.sign(self.velocity),
                            np.sign(force) * np.minimum(np.abs(force), FRICTION))
        velocity = self.velocity + (force - friction - DAMPING * self.velocity) * DT
        self.velocity = np.where(moving & (np.sign(velocity) != np.sign(self.velocity)) & (np.abs(force) <= FRICTION),
                                 0.0, velocity)
        self.position = self.position + self.velocity * DT
        self.elapsed += 1
        inside = (self.position >= GOAL_LOW) & (self.position <= GOAL_HIGH)
        progress = np.where(self.reached, 0.0, np.minimum(self.position, GOAL_LOW) - before)
        reward = (inside & ~self.reached).astype(np.float64) + PROGRESS_WEIGHT * progress
        self.reached |= inside
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = self.elapsed >= self.max_episode_steps
        info = {"success": inside.copy(), "torque": force[:, None].copy(),
                "joint_velocity": self.velocity[:, None].copy(), "speed": np.abs(self.velocity),
                "position": self.position.copy(), "velocity": self.velocity.copy()}
        observation = self._observe()
        if self.autoreset and truncated.any():
            info["final_obs"] = observation.copy()
            for index in np.flatnonzero(truncated):
                self._reset_slot(index, episode_seed(self.base_seed, index, int(self.episode_counts[index])))
                self.episode_counts[index] += 1
            observation = self._observe()
        return observation, reward, terminated, truncated, info

    def render_frames(self) -> np.ndarray:
        """One RGB frame per slot of the scene now, shape (num_envs, size, size, 3), uint8 (like ManiSkill's)."""
        return render_scene(self.position, self.velocity, self.render_size)

    def render_slots(self, slots) -> np.ndarray:
        """The frames of some slots, (len(slots), size, size, 3) uint8 (ManiSkillBatchEnv.render_slots)."""
        slots = np.asarray(slots, dtype=np.int64)
        return render_scene(self.position[slots], self.velocity[slots], self.render_size)


# -- rendering ---------------------------------------------------------------------------------------------------
# A side view of the 1-D scene: a grey track, the goal band as a green panel above it, the mass as a red disk
# resting on the track. Pure numpy and exact (no sampling): a frame costs ~0.2 ms per slot at 128 x 128.
BACKGROUND = np.array([236.0, 236.0, 230.0], np.float32)
TRACK = np.array([90.0, 90.0, 90.0], np.float32)
GOAL = np.array([150.0, 210.0, 150.0], np.float32)
MASS = np.array([200.0, 40.0, 40.0], np.float32)
TRACK_ROW, DISK_RADIUS, GOAL_HEIGHT = 0.62, 0.055, 0.3  # as fractions of the frame size


def _to_pixels(x: np.ndarray, size: int) -> np.ndarray:
    return (np.asarray(x, np.float64) - VIEW_LOW) / (VIEW_HIGH - VIEW_LOW) * size


@lru_cache(maxsize=4)
def _background(size: int) -> np.ndarray:
    """The static scene: goal band and track, (size, size, 3) float32 (cached: callers copy before drawing)."""
    image = np.broadcast_to(BACKGROUND, (size, size, 3)).copy()
    track = int(round(TRACK_ROW * size))
    low, high = _to_pixels(np.array([GOAL_LOW, GOAL_HIGH]), size)
    columns = np.arange(size) + 0.5
    in_goal = (columns >= low) & (columns <= high)
    top = max(int(round(track - GOAL_HEIGHT * size)), 0)
    image[top:track, in_goal] = GOAL
    thickness = max(size // 64, 1)
    image[track:track + thickness] = TRACK
    image.setflags(write=False)
    return image


def render_scene(position: np.ndarray, velocity: np.ndarray, size: int) -> np.ndarray:
    """Frames of masses at `position` moving at `velocity` (one per entry), shape (N, size, size, 3) uint8.

    The camera has a finite exposure: each pixel shows the fraction of the last EXPOSURE_S seconds the disk
    covered it, so a fast mass is a motion-blurred streak and a resting one a sharp disk. A high-impulse
    crossing therefore looks different from a slow, controlled entry even in a single frame (the visual audit
    relies on it). Over the exposure the disk's centre sweeps [x - v T, x]; a pixel at height dy from the centre
    is covered while the centre is within the half-chord h = sqrt(r^2 - dy^2) of its column, so its coverage is
    |[col - h, col + h] n sweep| / |sweep|, with the sweep at least one pixel wide (which also antialiases).
    """
    position, velocity = np.asarray(position, np.float64), np.asarray(velocity, np.float64)
    background = _background(size)
    frames = np.broadcast_to(np.rint(background).astype(np.uint8), (len(position), size, size, 3)).copy()
    radius = DISK_RADIUS * size
    centre_row = TRACK_ROW * size - radius
    rows = np.arange(max(int(centre_row - radius), 0), min(int(np.ceil(centre_row + radius)) + 1, size))
    half_chord = np.sqrt(np.clip(radius ** 2 - (rows + 0.5 - centre_row) ** 2, 0.0, None))[None, :, None]
    end = _to_pixels(position, size)
    start = _to_pixels(position - velocity * EXPOSURE_S, size)
    low, high = np.minimum(start, end), np.maximum(start, end)
    widen = np.maximum(1.0 - (high - low), 0.0) / 2
    low, high = (low - widen)[:, None, None], (high + widen)[:, None, None]
    columns = (np.arange(size) + 0.5)[None, None, :]
    overlap = np.minimum(columns + half_chord, high) - np.maximum(columns - half_chord, low)
    coverage = (np.clip(overlap, 0.0, None) / (high - low)).astype(np.float32)[..., None]  # (N, rows, size, 1)
    band = background[rows][None]
    frames[:, rows] = np.rint(band + coverage * (MASS - band)).astype(np.uint8)  # only the disk's rows change
    return frames
