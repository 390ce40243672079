#!/usr/bin/env python
"""Arithmetic fingerprint of this machine's numpy / torch float32 kernels, in about a second.

Run it on two machines (same venv / same wheels) and compare the lines: equal hashes mean the kernels pgsim's
training uses (numpy tanh/exp/matmul in the rollouts, torch Linear forward/backward, reductions and fused Adam in
the update) give the same bits there; a differing line names the operation whose kernel differs.

    python scripts/arith_fingerprint.py            # one line per operation + a total, under pgsim's pins
    python scripts/arith_fingerprint.py --short    # the total only
    python scripts/arith_fingerprint.py --raw      # without pgsim's pins (the libraries' own kernel choice)

The result depends on the CPU's SIMD level and on env vars that pin kernels (pgsim/arithmetic.py pins the ones that
matter): NPY_DISABLE_CPU_FEATURES, OPENBLAS_CORETYPE, ATEN_CPU_CAPABILITY, MKL_CBWR / MKL_ENABLE_INSTRUCTIONS,
ONEDNN_MAX_CPU_ISA, and thread counts (it runs torch with 1 thread, as pgsim's train cells do by default).
"""
from __future__ import annotations

import hashlib
import os
import sys


def _h(*arrays) -> str:
    digest = hashlib.sha256()
    for array in arrays:
        digest.update(array.tobytes())
    return digest.hexdigest()[:12]


def measure() -> dict[str, str]:
    """A short hash per operation, in a fixed order."""
    import numpy as np
    import torch

    torch.set_num_threads(1)
    lines: dict[str, str] = {}
    rng = np.random.default_rng(12345)

    # numpy elementwise (SIMD-dispatched loops) on a fixed float32 array
    x = np.concatenate([np.linspace(-12, 12, 20001, dtype=np.float32),
                        (rng.standard_normal(20000) * 3).astype(np.float32)])
    lines["np.tanh"] = _h(np.tanh(x))
    lines["np.exp"] = _h(np.exp(x))
    lines["np.log"] = _h(np.log(np.abs(x) + np.float32(1e-3)))
    lines["np.sum"] = _h(np.array([x.sum(), (x * x).sum()], dtype=np.float32))
    # numpy Generator normal draws (the rollouts' exploration noise)
    lines["np.rng.normal"] = _h(np.random.default_rng(0).standard_normal((64, 8), dtype=np.float32))

    # numpy matmul (OpenBLAS sgemm) at pgsim's rollout shapes: a 2x64 tanh MLP on 16 observations
    obs = rng.standard_normal((16, 35)).astype(np.float32)
    w1, b1 = rng.standard_normal((35, 64)).astype(np.float32) * 0.2, rng.standard_normal(64).astype(np.float32)
    w2, b2 = rng.standard_normal((64, 64)).astype(np.float32) * 0.2, rng.standard_normal(64).astype(np.float32)
    w3 = rng.standard_normal((64, 8)).astype(np.float32) * 0.2
    lines["np.matmul"] = _h(obs @ w1, rng.standard_normal((512, 64)).astype(np.float32) @ w2)
    lines["np.mlp"] = _h(np.tanh(np.tanh(obs @ w1 + b1) @ w2 + b2) @ w3)

    # torch elementwise and reductions (ATen vectorised kernels, chosen by CPU capability)
    t = torch.from_numpy(x.copy())
    lines["torch.tanh"] = _h(torch.tanh(t).numpy())
    lines["torch.exp"] = _h(torch.exp(t).numpy())
    lines["torch.sum"] = _h(torch.stack([t.sum(), t.mean(), (t * t).sum()]).numpy())

    # torch Linear forward/backward (MKL / oneDNN sgemm) and a fused Adam step, as pgsim's PPO update does
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(35, 64), torch.nn.Tanh(), torch.nn.Linear(64, 64), torch.nn.Tanh(),
                              torch.nn.Linear(64, 8))
    batch = torch.from_numpy(rng.standard_normal((512, 35)).astype(np.float32))
    target = torch.from_numpy(rng.standard_normal((512, 8)).astype(np.float32))
    out = net(batch)
    lines["torch.linear.fwd"] = _h(out.detach().numpy())
    loss = ((out - target) ** 2).mean()
    loss.backward()
    lines["torch.linear.bwd"] = _h(*[p.grad.numpy() for p in net.parameters()])
    optimizer = torch.optim.Adam(net.parameters(), lr=3e-4, eps=1e-5, fused=True)
    for _ in range(3):
        optimizer.zero_grad()
        ((net(batch) - target) ** 2).mean().backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 0.5)
        optimizer.step()
    lines["torch.adam(fused)"] = _h(*[p.detach().numpy() for p in net.parameters()])
    return lines


def fingerprint() -> str:
    """The total: equal on two machines when every measured kernel gives the same bits."""
    lines = measure()
    return hashlib.sha256("".join(f"{k}={v};" for k, v in lines.items()).encode()).hexdigest()[:12]


def main() -> None:
    import numpy as np
    import torch

    lines = measure()
    total = fingerprint()
    if "--short" in sys.argv:
        print(total)
        return
    simd = "?"
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as features
        simd = ",".join(k for k in ("X86_V2", "X86_V3", "X86_V4", "AVX512_ICL", "AVX512_SPR") if features.get(k))
    except ImportError:
        pass
    from pgsim.arithmetic import openblas_core  # after numpy loaded: in --raw mode its pins change nothing

    print(f"numpy {np.__version__} simd[{simd}] openblas-core {openblas_core()} | torch {torch.__version__} "
          f"capability {torch.backends.cpu.get_cpu_capability()} mkl {torch.backends.mkl.is_available()}")
    for key, value in KERNEL_ENV.items():
        if value:
            print(f"  {key}={value}")
    for key, value in lines.items():
        print(f"{key:20s} {value}")
    print(f"{'TOTAL':20s} {total}")


KERNEL_ENV = {key: os.environ.get(key) for key in ("NPY_DISABLE_CPU_FEATURES", "OPENBLAS_CORETYPE",
                                                  "ATEN_CPU_CAPABILITY", "MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS",
                                                  "ONEDNN_MAX_CPU_ISA")}

if __name__ == "__main__":
    if "--raw" not in sys.argv:
        import pgsim  # noqa: F401 - sets the kernel pins before numpy and torch load
        KERNEL_ENV.update({key: os.environ.get(key) for key in KERNEL_ENV})
    main()
