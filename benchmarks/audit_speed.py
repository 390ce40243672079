"""What the visual audit costs on this CPU, each number measured side by side in one run.

1. Frames/s embedded by each encoder at batch 32 (128 x 128 frames rendered by the toy), one torch thread (what
   a worker runs with: train cells set ppo.torch_threads, 1 by default, and a replay cell has one CPU).
2. One checkpoint's nominal replay of PushCube (20 episodes x 50 steps in 4 slots: what a replay cell runs)
   plain, with rendering only (every `every`-th step at 128 x 128, no encoder) with ManiSkill's full Panda meshes
   and with the light ones (`audit.meshes`), and audited with the shipped encoder at each stride (light meshes,
   the default; and full meshes at the first stride); rounds alternate the sides so load from anything else on
   the 2 shared cores hits all alike. Prints each side's wall and CPU time over plain (goal: audited <= 1.25),
   and splits the first stride's extra time into rendering and embedding per frame. The checkpoint is untrained:
   every episode runs the full horizon whatever the policy, so its time is a trained checkpoint's.

    .venv/bin/python benchmarks/audit_speed.py [--rounds 3] [--every 10,25,50] [--threads 1] [--skip-clip]

The clip row uses randomly initialised ViT-B-32 weights saved to a temporary file (the same architecture and
arithmetic as OpenAI's weights; no weights file ships with any package).
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import tempfile
import time

import pgsim  # noqa: F401 - first: the kernel pins must be set before numpy and torch load

# isort: split

import numpy as np
import torch

from pgsim.schema.cells import expand_cells
from pgsim.schema.registry import mesh_identity
from pgsim.schema.spec import parse_spec
from pgsim.workers.audit.encoders import load_encoder
from pgsim.workers.envs.point_mass import render_scene
from pgsim.workers.replay import replay_checkpoint
from pgsim.workers.train import Agent

TASK = "PushCube-v1"
SIZE = 128


def toy_frames(episodes: int, frames: int) -> np.ndarray:
    """(episodes, frames + 1, 128, 128, 3) frames of masses moving along the toy's track."""
    rng = np.random.default_rng(0)
    positions = rng.uniform(-0.2, 2.2, (episodes, frames + 1))
    velocities = rng.uniform(-1.5, 1.5, (episodes, frames + 1))
    return render_scene(positions.ravel(), velocities.ravel(), SIZE).reshape(episodes, frames + 1, SIZE, SIZE, 3)


def encoder_rates(clip_file: str | None, seconds: float = 4.0) -> None:
    frames = toy_frames(8, 4)  # 32 embedded frames per call: one batch
    names = ["frame_diff", "efficientnet_lite0"] + (["clip"] if clip_file else [])
    for name in names:
        encoder = load_encoder(name, clip_checkpoint=clip_file, batch=32)
        encoder.embed_episodes(frames[:1])  # the first forward pass sets up kernels
        started, embedded = time.perf_counter(), 0
        while time.perf_counter() - started < seconds or embedded == 0:
            encoder.embed_episodes(frames)
            embedded += 32
        rate = embedded / (time.perf_counter() - started)
        print(f"  {name:<19} {rate:8.1f} frames/s ({1000 / rate:7.2f} ms/frame), batch 32, {SIZE}x{SIZE}, "
              f"{torch.get_num_threads()} torch thread(s)", flush=True)


def write_clip_file(folder: str) -> str:
    from pgsim.workers.audit.encoders import _clip_architecture

    model = _clip_architecture("ViT-B-32")  # open_clip's architecture, randomly initialised
    path = os.path.join(folder, "clip-random-vit-b-32.pt")
    torch.save(model.visual.state_dict(), path)  # the image tower alone: what the encoder loads
    return path


def replay_payloads(strides: list[int], meshes: str) -> dict[str, dict]:
    """The nominal replay cell of a one-checkpoint PushCube study: plain; rendering only (the first stride's
    frames, no encoder); audited at each stride (with the full meshes, the first stride only). All keep the plain
    cell's id, so they replay the same seeds."""
    spec = parse_spec({"study": "audit-speed", "tasks": [TASK], "methods": ["vanilla"], "seeds": [0],
                       "budgets": [1024], "ppo": {"checkpoint_every": 1024},
                       "replay": {"families": ["nominal"], "episodes": 20}})
    plain = next(cell for cell in expand_cells(spec) if cell.kind == "replay").payload()
    payloads = {"plain": plain}
    for every in strides if meshes == "light" else strides[:1]:
        audit = {"encoders": ["efficientnet_lite0"], "weights": {"efficientnet_lite0": None}, "size": SIZE,
                 "every": every, "saved_episodes": 1, "batch": 32, "meshes": mesh_identity(meshes)}
        if len(payloads) == 1:
            payloads[f"rendered every {every}"] = _with_audit(plain, {**audit, "encoders": [], "weights": {}})
        payloads[f"audited every {every}"] = _with_audit(plain, audit)
    return payloads


def _with_audit(payload: dict, audit: dict) -> dict:
    audited = copy.deepcopy(payload)
    audited["identity"]["audit"] = audit
    return audited


def _one_episode(payload: dict) -> dict:
    short = copy.deepcopy(payload)
    short["identity"]["episodes"] = 1
    return short


def measure(agent, payloads: dict[str, dict], rounds: int) -> tuple[dict[str, float], dict[str, float]]:
    """Median wall and CPU seconds of each side over `rounds` rounds that alternate the sides, after one warm-up
    episode per side outside every timer (as in a long-lived worker: ManiSkill's CPU renderer compiles its
    pipeline on the first frame, ~8 s; the encoder's weights are read and its first forward pass sets up)."""
    started = time.perf_counter()
    for payload in payloads.values():
        replay_checkpoint(agent, _one_episode(payload), max_slots=1, frame_rows=[], embedding_rows=[])
    print(f"  warm-up: {time.perf_counter() - started:.1f} s", flush=True)
    wall: dict[str, list[float]] = {side: [] for side in payloads}
    cpu: dict[str, list[float]] = {side: [] for side in payloads}
    counts: dict[str, tuple[int, int]] = {}
    for _ in range(rounds):
        for side, payload in payloads.items():
            frames, embeddings = [], []
            started, cpu_started = time.perf_counter(), time.process_time()
            replay_checkpoint(agent, payload, max_slots=4, frame_rows=frames, embedding_rows=embeddings)
            wall[side].append(time.perf_counter() - started)
            cpu[side].append(time.process_time() - cpu_started)
            counts[side] = (len(frames), len(embeddings))
    wall_median = {side: statistics.median(values) for side, values in wall.items()}
    cpu_median = {side: statistics.median(values) for side, values in cpu.items()}
    for side in payloads:
        ratio = (f"x plain: wall {wall_median[side] / wall_median['plain']:.2f}, "
                 f"CPU {cpu_median[side] / cpu_median['plain']:.2f}") if side != "plain" else ""
        print(f"  {side:<17} wall {wall_median[side]:6.2f} s, CPU {cpu_median[side]:6.2f} s "
              f"(wall by round: {', '.join(f'{t:.1f}' for t in wall[side])}); {counts[side][0]:3d} PNG, "
              f"{counts[side][1]:3d} embeddings  {ratio}", flush=True)
    return wall_median, cpu_median


def compare_replays(rounds: int, strides: list[int]) -> None:
    """The light meshes' sides first, then the full meshes' (each phase alternates its own sides and has its own
    plain side: a full-mesh replay between two light ones leaves the renderer's caches to the other meshes)."""
    from pgsim.workers.envs import make_env

    probe = make_env(TASK, replay_payloads(strides, "light")["plain"]["parent"]["env"], num_envs=1,
                     autoreset=False)
    torch.manual_seed(0)
    agent = Agent(probe.obs_dim, probe.act_dim, 64).eval()
    del probe
    results = {}
    for meshes in ("light", "full"):
        print(f"  {meshes} meshes (audit.meshes: {meshes})", flush=True)
        results[meshes] = measure(agent, replay_payloads(strides, meshes), rounds)
    first = strides[0]
    frames = 20 * len(range(first, 51, first))
    for label, index in (("wall", 0), ("CPU", 1)):
        light, full = results["light"][index], results["full"][index]
        per_frame = {meshes: (median[f"rendered every {first}"] - median["plain"]) / frames * 1000
                     for meshes, median in (("light", light), ("full", full))}
        print(f"  -> {label}, every {first}: a frame costs {per_frame['full']:.1f} ms to render with the full "
              f"meshes, {per_frame['light']:.1f} ms with the light ones, "
              f"{(light[f'audited every {first}'] - light[f'rendered every {first}']) / frames * 1000:.1f} ms to "
              f"embed; a 50-step episode simulates in {light['plain'] / 20 * 1000:.0f} ms")
    wall, cpu = results["light"]
    for every in strides:
        print(f"  -> audited every {every} ({len(range(every, 51, every))} frame(s) an episode) / plain: wall "
              f"{wall[f'audited every {every}'] / wall['plain']:.2f}, CPU "
              f"{cpu[f'audited every {every}'] / cpu['plain']:.2f} (goal <= 1.25)")
    wall, cpu = results["full"]
    print(f"  -> with the full meshes, audited every {first} / plain: wall "
          f"{wall[f'audited every {first}'] / wall['plain']:.2f}, "
          f"CPU {cpu[f'audited every {first}'] / cpu['plain']:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--every", default="10,25,50", help="audit strides to compare, comma-separated")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--skip-clip", action="store_true")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    torch.set_num_threads(args.threads)
    print(f"1. encoders (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)", flush=True)
    with tempfile.TemporaryDirectory() as folder:
        encoder_rates(None if args.skip_clip else write_clip_file(folder))
    print(f"2. {TASK} nominal replay, 20 episodes x 50 steps, 4 slots, {SIZE}x{SIZE} frames, efficientnet_lite0, "
          f"medians of {args.rounds} alternated rounds", flush=True)
    compare_replays(args.rounds, [int(every) for every in args.every.split(",")])


if __name__ == "__main__":
    main()
