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
