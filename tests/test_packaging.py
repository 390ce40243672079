import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_holds_only_the_pgsim_package(tmp_path):
    subprocess.run([sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(tmp_path), str(ROOT)],
                   check=True, capture_output=True)
    wheel = next(tmp_path.glob("pgsim-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    top_level = {name.split("/")[0] for name in names}
    assert top_level == {"pgsim", next(n for n in top_level if n.endswith(".dist-info"))}
    for sub in ("schema", "store", "workers", "workers/envs", "orchestrator", "analysis", "dags"):
        assert f"pgsim/{sub}/__init__.py" in names, sub
    assert "pgsim/dags/toy.yaml" in names
    light = {name.rsplit("/", 1)[1] for name in names if name.startswith("pgsim/workers/envs/assets/panda_light/")}
    assert {"manifest.json", "link0.glb", "hand.glb", "finger.glb"} <= light, light  # the audit's light meshes
    assert not any(name.startswith("pgsim/tests") for name in names)


def test_a_file_that_imports_pgsim_for_the_kernel_pins_imports_it_before_numpy_and_torch():
    """`import pgsim` first sets the kernel pins (pgsim/arithmetic.py); a file that says it does so must not load
    numpy, torch, pyarrow or duckdb before it (isort would sort them first: `# isort: split` keeps the order)."""
    import ast
    from pathlib import Path

    heavy = ("numpy", "torch", "pyarrow", "duckdb", "sapien", "mani_skill")
    root = Path(__file__).resolve().parents[1]
    checked = []
    for path in sorted(root.glob("*/**/*.py")):
        if ".venv" in path.parts or "build" in path.parts:
            continue
        source = path.read_text()
        if "import pgsim  # noqa: F401" not in source:
            continue
        modules = []
        for node in ast.parse(source).body:
            if isinstance(node, ast.Import):
                modules += [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                modules.append(node.module)
        if "pgsim" not in modules:  # imported inside a function (arith_fingerprint's --raw), or this test
            continue
        first = modules.index("pgsim")
        early = [m for m in modules[:first] if m.split(".")[0] in heavy]
        assert not early, f"{path.relative_to(root)} imports {', '.join(early)} before pgsim"
        checked.append(path.name)
    assert "conftest.py" in checked and len(checked) >= 8
