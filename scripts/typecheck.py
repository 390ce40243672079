"""mypy over the package as it installs: `pgsim.schema.spec`, not a top-level `schema.spec`.

The repository keeps its code folders at the top (schema/, store/, ...) and pyproject's package-dir maps them into
`pgsim.*`; an editable install serves that map through an import hook mypy cannot follow, so mypy pointed at the
folders sees each as a top-level module and every name imported across them as Any. This script lays the same
map out as a tree of symlinks under build/typecheck/ (pgsim/schema -> ../../../schema, ...) and runs `mypy -p pgsim`
there, so a call from orchestrator/ into schema/ is checked against schema's real signatures. Exit status and
output are mypy's. `make lint` runs it.

    python scripts/typecheck.py            # the package, with pyproject's [tool.mypy] settings
    python scripts/typecheck.py -- --strict  # extra mypy arguments after --
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TREE = ROOT / "build" / "typecheck"


def package_map() -> dict[str, str]:
    """pyproject's package-dir: import package -> folder in the repository (pgsim.schema -> schema)."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return config["tool"]["setuptools"]["package-dir"]


def build_tree() -> Path:
    """build/typecheck/pgsim/... with a symlink per package folder (and pgsim/'s own modules); made fresh."""
    top = TREE / "pgsim"
    shutil.rmtree(top, ignore_errors=True)
    mapping = package_map()
    top.mkdir(parents=True)
    for path in (ROOT / mapping["pgsim"]).glob("*.py"):
        (top / path.name).symlink_to(path)
    # the deepest packages first would be shadowed by their parent's link: link only the top folder of each chain
    for package, folder in sorted(mapping.items()):
        parts = package.split(".")
        if len(parts) == 1:
            continue  # pgsim/ itself: its modules are linked above
        if len(parts) != 2:
            parent_folder = mapping.get(".".join(parts[:-1]))
            if parent_folder is not None and Path(folder).parent == Path(parent_folder):
                continue  # pgsim.workers.envs is workers/envs: inside the pgsim/workers link already
            raise SystemExit(f"pyproject.toml: package {package} maps to {folder}, outside its parent's folder; "
                             "scripts/typecheck.py links only folders nested as their packages are")
        (top / parts[1]).symlink_to(ROOT / folder, target_is_directory=True)
    return TREE


def main(argv: list[str]) -> int:
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    tree = build_tree()
    command = [sys.executable, "-m", "mypy", "--config-file", str(ROOT / "pyproject.toml"),
               "--cache-dir", str(ROOT / ".mypy_cache" / "package"), "-p", "pgsim", *extra]
    env = {**os.environ, "MYPYPATH": str(tree)}
    return subprocess.call(command, cwd=tree, env=env)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
