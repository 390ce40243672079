"""Pinned CPU kernels, so a cell id gives the same bits on every x86-64 machine with AVX2 and FMA.

numpy's matrix product (OpenBLAS) and torch's (MKL, with its tanh/exp and the QR of the orthogonal init) pick a
kernel by the CPU they find: an AVX-512 Intel, an AVX2-only Intel and an AMD machine round differently in the last
bit, and PPO turns a last-bit difference into a different policy within a few iterations (the ManiSkill issue's
PushCube numbers of one cell id on two machines: see docs/architecture.md, "Determinism"). These variables choose one
kernel for all of them. They must be set before numpy and torch load their libraries: `import pgsim` (which every entry
point does first) sets them, and a Ray worker, local or on a joined cluster, imports pgsim when it unpickles its first
cell, before anything has loaded numpy or torch there. A process that loaded them first is refused by run_cell in one
line (`kernel_problem`). A variable the user has set already is left as it is.

Measured on this machine: ~1-3% slower cells. Not pinned: PhysX's own arithmetic, and machines without AVX2/FMA
(where Haswell kernels would not run) or other architectures, whose bits differ from these.
"""

from __future__ import annotations

import functools
import os
import platform
from collections.abc import Callable, Iterable, Mapping
from typing import Any, cast

PINS = {
    "OPENBLAS_CORETYPE": "Haswell",  # numpy's OpenBLAS: the AVX2+FMA sgemm kernel, whatever the core
    "MKL_CBWR": "COMPATIBLE",  # torch's MKL: conditional numerical reproducibility across CPU vendors and levels
    "ATEN_CPU_CAPABILITY": "avx2",  # torch's vectorised elementwise kernels
}


def _cpu_has_avx2_fma() -> bool:
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return {"avx2", "fma"} <= flags
    except OSError:
        pass
    return False


def applicable_pins() -> dict[str, str]:
    """The pins this machine can take (none off x86-64, or without AVX2 and FMA)."""
    if platform.machine().lower() not in ("x86_64", "amd64") or not _cpu_has_avx2_fma():
        return {}
    return dict(PINS)


def pin_kernels() -> dict[str, str | None]:
    """Set the pins in this process's environment (a value already set wins); returns what is in effect."""
    for key, value in applicable_pins().items():
        os.environ.setdefault(key, value)
    return in_effect()


def in_effect() -> dict[str, str | None]:
    """The pin variables as this process sees them (recorded in every manifest)."""
    return {key: os.environ.get(key) for key in PINS}


def openblas_core() -> str | None:
    """The core type numpy's OpenBLAS runs kernels for (None when it cannot be asked)."""
    import ctypes
    import glob

    import numpy

    for library in glob.glob(os.path.join(os.path.dirname(numpy.__file__), os.pardir, "numpy.libs", "*openblas*")):
        try:
            handle = ctypes.CDLL(library)
        except OSError:
            continue
        for name in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename", "openblas_get_corename64_",
                     "openblas_get_corename"):
            if hasattr(handle, name):
                function = getattr(handle, name)
                function.restype = ctypes.c_char_p
                corename: bytes = function()
                return corename.decode()
    return None


def kernel_problem() -> str | None:
    """Why this process does not compute with the pinned kernels, or None when it does (or cannot be pinned)."""
    pins = applicable_pins()
    if not pins:
        return None
    changed = [f"{key}={os.environ.get(key)}" for key, value in pins.items() if os.environ.get(key) != value]
    if changed:
        return f"the environment sets {', '.join(changed)} over pgsim's kernel pins"
    core = openblas_core()
    if core is not None and core.lower() != pins["OPENBLAS_CORETYPE"].lower():
        return (f"numpy's OpenBLAS runs {core} kernels: numpy was loaded before pgsim set OPENBLAS_CORETYPE "
                "(import pgsim before numpy, or set the variables in the environment)")
    import torch

    capability = torch.backends.cpu.get_cpu_capability()
    if capability.lower() != pins["ATEN_CPU_CAPABILITY"]:
        return (f"torch runs {capability} kernels: torch was loaded before pgsim set ATEN_CPU_CAPABILITY "
                "(import pgsim before torch, or set the variables in the environment)")
    return None


# -- the numeric environment a manifest records (docs/spec.md, "Numeric environment") --------------------------------
# Flags that decide which kernels OpenBLAS, MKL and ATen pick; the rest of /proc/cpuinfo's list does not.
KERNEL_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512dq", "avx512bw", "avx512vl",
                "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16")
LIBRARIES = ("numpy", "torch", "sapien", "mani_skill")


def _cpu_model_and_flags() -> tuple[str | None, list[str]]:
    model: str | None = None
    flags: set[str] = set()
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if model is None and line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                elif not flags and line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return model or platform.processor() or None, [flag for flag in KERNEL_FLAGS if flag in flags]


def _library_versions() -> dict[str, str | None]:
    from importlib import metadata

    versions: dict[str, str | None] = {}
    for name in LIBRARIES:
        try:
            versions[name] = metadata.version(name.replace("_", "-"))
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


@functools.lru_cache(maxsize=1)  # fixed for the life of a process; run_cell asks once per cell
def numeric_environment() -> dict[str, Any]:
    """What decides this process's floating-point bits, recorded in every manifest: the CPU (model and the
    kernel-relevant flags), the kernels numpy's OpenBLAS and torch actually run, and the library versions.
    Two machines that differ here may give different numbers for one cell id (docs/architecture.md, "Determinism")."""
    import numpy
    import torch

    model, flags = _cpu_model_and_flags()
    mkl_available = cast(Callable[[], bool], torch.backends.mkl.is_available)  # torch leaves it unannotated
    blas: dict[str, Any]
    try:  # numpy >= 1.26 describes its build as data
        blas = dict(numpy.show_config(mode="dicts").get("Build Dependencies", {}).get("blas", {}))
    except TypeError:
        blas = {}
    return {"machine": platform.machine(), "cpu": model, "cpu_flags": flags,
            "blas": f"{blas.get('name', 'unknown')} {blas.get('version', '')}".strip(),
            "blas_core": openblas_core(), "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "torch_mkl": bool(mkl_available()), "versions": _library_versions()}


def environment_label(environment: dict[str, Any]) -> str:
    """One line naming a recorded numeric environment (what `pgsim status` and the report list)."""
    versions = " ".join(f"{name} {version}" for name, version in sorted((environment.get("versions") or {}).items())
                        if version)
    return (f"{environment.get('cpu') or environment.get('machine') or 'unknown CPU'} "
            f"[{','.join(environment.get('cpu_flags') or []) or 'no kernel flags'}], "
            f"{environment.get('blas') or 'BLAS ?'} core {environment.get('blas_core') or '?'}, "
            f"torch {environment.get('torch_cpu_capability') or '?'}, {versions or 'versions unknown'}")


def environment_mix(environments: Iterable[dict[str, Any] | None]) -> str | None:
    """The line readers print when committed cells were computed in more than one numeric environment (each
    cell's manifest's `numeric_env`): each distinct environment with its cell count (cells whose manifest predates
    the record, None, as 'not recorded'); None when every recorded cell shares one environment, or nothing is
    recorded."""
    counts: dict[str, int] = {}
    for environment in environments:
        label = "not recorded" if environment is None else environment_label(environment)
        counts[label] = counts.get(label, 0) + 1
    if len(counts) < 2:
        return None
    listed = "; ".join(f"{label} ({count} cells)" for label, count in sorted(counts.items(), key=lambda kv: -kv[1]))
    return (f"the store mixes {len(counts)} numeric environments, whose bits differ for one cell id: {listed} "
            "(docs/spec.md, \"Numeric environment\")")


def mixed_runs(manifests: Iterable[Any]) -> dict[str, dict[str, int]]:
    """run_id -> {environment label: train segments} of the training runs whose committed segments were computed
    in more than one numeric environment (`manifests`: train cells' manifests with `run_id` and `numeric_env`). Each
    segment continues the one before from its resume state, so such a run is one valid computation that a rerun on
    any one machine does not reproduce: its later segments follow other bits."""
    runs: dict[str, dict[str, int]] = {}
    for manifest in manifests:
        if getattr(manifest, "kind", "train") != "train" or not getattr(manifest, "run_id", None):
            continue
        env = manifest.numeric_env
        label = "not recorded" if env is None else environment_label(env)
        counts = runs.setdefault(manifest.run_id, {})
        counts[label] = counts.get(label, 0) + 1
    return {run_id: counts for run_id, counts in sorted(runs.items()) if len(counts) > 1}


def mixed_runs_text(mixed: dict[str, dict[str, int]], names: Mapping[str, tuple[str, int]] | None = None
                    ) -> str | None:
    """One line for `pgsim status` and the report: how many runs mix environments, and which: by `names`
    (run_id -> (its task and method, its seed)) grouped per task and method, else by run id."""
    if not mixed:
        return None
    named = names or {}
    groups: dict[str, list[str]] = {}
    for run_id in mixed:
        what, seed = named.get(run_id, (run_id, -1))
        groups.setdefault(what, []).append("" if seed < 0 else str(seed))
    shown = "; ".join(what + (f" seeds {', '.join(sorted(seeds, key=int))}" if all(seeds) else "")
                      for what, seeds in sorted(groups.items()))
    return (f"{len(mixed)} training runs have segments computed in more than one numeric environment (a resume "
            f"state carried across machines), so a rerun on one machine reproduces none of them: {shown}")
