"""What the CLIP-reward baseline's visual term costs per training step, side by side with the same PPO without it.

Trains a few PPO iterations of one task (default PushCube-v1, default PPO settings: 16 envs x 64 steps, one torch
thread, CPU simulator) as `vanilla`, then as a visual method with each encoder (render every `--stride` steps of
each env's episode and its reset frame at the audit's 128 px with the default light robot meshes, embed, score on a
manifold). Prints seconds per 1,000
env steps of each, their ratio, and the visual term's own share (render + embed + score, timed inside the term).

The manifold is fit on embeddings of frames of a few random-action episodes of the same task: a k-NN search over a
few hundred points is a rounding error next to the encoder, so the timing does not depend on which frames they are.
clip runs open_clip's ViT-B-32 with random weights saved to a temporary file (the same forward pass as real weights;
no model hub is reachable). Env build time is reported apart: a train cell pays it once per segment either way.

    .venv/bin/python benchmarks/visual_reward_cost.py --iterations 2 --encoders frame_diff,efficientnet_lite0,clip
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import pgsim  # noqa: F401 - first: it pins the CPU kernels before numpy and torch load

# isort: split

import numpy as np
import torch

from pgsim.schema.registry import TASKS, mesh_identity
from pgsim.schema.spec import PPOConfig, ResolvedMethod
from pgsim.workers.audit.encoders import load_encoder
from pgsim.workers.audit.manifold import Manifold
from pgsim.workers.envs import make_env
from pgsim.workers.train import train_segment
from pgsim.workers.visual_reward import VisualReward

SIZE = 128  # the audit's default frame size


def random_clip_checkpoint(folder: str) -> str:
    import open_clip

    path = str(Path(folder) / "clip-random.pt")
    torch.save(open_clip.create_model("ViT-B-32", pretrained=None).state_dict(), path)
    return path


MESHES = mesh_identity("light")  # the robot meshes a spec's default audit draws with (audit.meshes: light)


def fit_manifold(task: str, encoder, stride: int, episodes: int = 8) -> Manifold:
    """A manifold of `episodes` random-action episodes' frames (every `stride` steps) of `task`."""
    env = make_env(task, TASKS[task].env_defaults(),
                   num_envs=episodes, autoreset=False, render_size=SIZE, render_meshes=MESHES)
    rng = np.random.default_rng(0)
    env.reset(np.arange(episodes))
    frames = [env.render_frames()]
    for step in range(1, env.max_episode_steps + 1):
        env.step(rng.uniform(env.action_low, env.action_high, (episodes, env.act_dim)))
        if step % stride == 0:
            frames.append(env.render_frames())
    vectors = encoder.embed_episodes(np.stack(frames, axis=1))  # (E, F, D)
    groups = np.repeat(np.arange(episodes), vectors.shape[1])
    return Manifold.fit(vectors.reshape(-1, vectors.shape[-1]), groups, k=5)


def timed_training(task: str, ppo: PPOConfig, encoder=None, manifold=None, stride: int = 10) -> dict:
    env_settings = TASKS[task].env_defaults()
    started = time.perf_counter()
    env = make_env(task, env_settings, num_envs=ppo.num_envs, render_size=SIZE if encoder else None,
                   render_meshes=MESHES)
    built = time.perf_counter() - started
    if encoder is None:
        method, term = ResolvedMethod.model_validate({"name": "vanilla", "cost": "none", "lambda": 0.0}), None
    else:
        method = ResolvedMethod.model_validate({"name": "clip_reward", "cost": "visual", "lambda": 0.05, "visual": {
            "stride": stride, "encoder": encoder.name, "size": SIZE, "batch": 32, "manifold_cell_id": "bench",
            "meshes": MESHES}})
        term = VisualReward(env, encoder, manifold, stride)
    rows: list[dict] = []
    train_segment(env, ppo, method, 0, 0, None, rows.append, term)
    seconds = [ppo.batch_size / row["steps_per_s"] for row in rows]  # each PPO iteration: rollout + update
    steady = rows[1:] or rows  # the first iteration also pays the renderer's one-off start (seconds)
    steady_steps = ppo.batch_size * len(steady)
    return {"build_s": built, "first_s": seconds[0], "per_1k": 1000 * sum(seconds[-len(steady):]) / steady_steps,
            "visual_per_1k": 1000 * sum(row.get("visual_s", 0.0) for row in steady) / steady_steps,
            "render_per_1k": 1000 * sum(row.get("visual_render_s", 0.0) for row in steady) / steady_steps,
            "frames_per_1k": 1000 * sum(row.get("visual_frames", 0) for row in steady) / steady_steps}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="PushCube-v1")
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--stride", type=int, default=10)
    parser.add_argument("--encoders", default="frame_diff,efficientnet_lite0,clip")
    args = parser.parse_args()
    base = PPOConfig()
    ppo = PPOConfig(checkpoint_every=base.batch_size * args.iterations)
    steps = ppo.checkpoint_every
    torch.set_num_threads(ppo.torch_threads)
    with tempfile.TemporaryDirectory() as folder:
        encoders = {}
        for name in args.encoders.split(","):
            clip = random_clip_checkpoint(folder) if name == "clip" else None
            encoders[name] = load_encoder(name, clip_checkpoint=clip, batch=32)
        plain = timed_training(args.task, ppo)
        print(f"{args.task}, {steps} env steps ({args.iterations} PPO iterations of {ppo.batch_size}), one torch "
              f"thread, frames {SIZE} px every {args.stride} steps + each reset frame; seconds per 1k env steps "
              "over iterations 2.. (the first is shown apart: it also starts the renderer). Each visual run sits "
              "between two plain runs, and its ratio is to their mean, so load from other work hits both sides")
        print(f"  without the visual reward: {plain['per_1k']:.2f} s per 1k env steps (first iteration "
              f"{plain['first_s']:.1f} s, env build {plain['build_s']:.1f} s)")
        for name, encoder in encoders.items():
            manifold = fit_manifold(args.task, encoder, args.stride)
            result = timed_training(args.task, ppo, encoder, manifold, args.stride)
            after = timed_training(args.task, ppo)
            baseline = (plain["per_1k"] + after["per_1k"]) / 2
            print(f"  with {name:>18}: {result['per_1k']:.2f} s per 1k env steps = {result['per_1k'] / baseline:.2f}x "
                  f"the plain runs around it ({plain['per_1k']:.2f}, {after['per_1k']:.2f}); the term itself "
                  f"{result['visual_per_1k']:.2f} s, rendering {result['render_per_1k']:.2f} s of it: "
                  f"{result['frames_per_1k']:.0f} scored frames per 1k steps; first iteration "
                  f"{result['first_s']:.1f} s, env build {result['build_s']:.1f} s", flush=True)
            plain = after

if __name__ == "__main__":
    main()
