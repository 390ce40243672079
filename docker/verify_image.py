"""Check an environment against pyproject.toml: run at the end of each image build (and by tests/test_docker.py on
the project's own virtual environment), so an image whose packages drifted from the pins is never pushed.

    python docker/verify_image.py [--pyproject PATH] [--vulkan] [--cuda]

--vulkan also checks that SAPIEN finds a Vulkan device (the CPU image's lavapipe; the NVIDIA driver on a GPU host),
--cuda that torch sees a GPU. Prints one line per problem and exits 2 when there is any, 0 otherwise.
"""

from __future__ import annotations

import argparse
import re
import sys
import tomllib
from importlib import metadata
from pathlib import Path

PIN = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(?:\[[^\]]*\])?\s*==\s*([^\s;,]+)\s*$")


def normalize(name: str) -> str:
    """PEP 503 names: `Mani_Skill` and `mani-skill` are one distribution."""
    return re.sub(r"[-_.]+", "-", name).lower()


def pinned_dependencies(pyproject: Path) -> dict[str, str]:
    """{normalized name: version} of [project].dependencies; every entry must be an exact `==` pin."""
    dependencies = tomllib.loads(pyproject.read_text())["project"]["dependencies"]
    pins = {}
    for requirement in dependencies:
        match = PIN.match(requirement)
        if match is None:
            raise ValueError(f"{pyproject}: dependency {requirement!r} is not pinned with ==")
        pins[normalize(match.group(1))] = match.group(2)
    return pins


def public_version(version: str) -> str:
    """`2.14.1+cu130` satisfies the pin `2.14.1`: a local label is a build variant of that release."""
    return version.split("+", 1)[0]


def pin_problems(pins: dict[str, str]) -> list[str]:
    problems = []
    for name, wanted in sorted(pins.items()):
        try:
            installed = metadata.version(name)
        except metadata.PackageNotFoundError:
            problems.append(f"{name}=={wanted} is pinned in pyproject.toml but not installed")
            continue
        if public_version(installed) != wanted:
            problems.append(f"{name} {installed} is installed but pyproject.toml pins {name}=={wanted}")
    return problems


def vulkan_problems() -> list[str]:
    try:
        import sapien

        sapien.render.RenderSystem("cpu")  # raises "failed to find a rendering device" without a Vulkan driver
    except Exception as error:  # noqa: BLE001 - any failure here means ManiSkill cells cannot run
        return [f"SAPIEN finds no Vulkan device: {str(error).splitlines()[0] if str(error) else type(error).__name__}"]
    return []


def cuda_problems() -> list[str]:
    import torch

    return [] if torch.cuda.is_available() else ["torch sees no CUDA device (run with --gpus all on a GPU host)"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pyproject", type=Path, default=Path("pyproject.toml"))
    parser.add_argument("--vulkan", action="store_true")
    parser.add_argument("--cuda", action="store_true")
    args = parser.parse_args(argv)
    try:
        problems = pin_problems(pinned_dependencies(args.pyproject))
    except (OSError, ValueError, KeyError, tomllib.TOMLDecodeError) as error:
        problems = [f"{args.pyproject}: cannot read the dependency pins ({error})"]
    if args.vulkan:
        problems += vulkan_problems()
    if args.cuda:
        problems += cuda_problems()
    for problem in problems:
        print(problem, file=sys.stderr)
    if not problems:
        print(f"{args.pyproject}: every pinned dependency is installed at its pinned version")
    return 2 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
