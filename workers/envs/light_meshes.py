"""Light robot meshes for the audit's frames (`audit.meshes: light`, the default).

On a CPU machine SAPIEN renders through lavapipe, a software rasterizer, and the Panda's visual meshes (135k
triangles of CAD export) are most of a frame's cost: ~48 of ~62 ms at 128 x 128. `assets/panda_light/` holds
copies of those meshes with a tenth of their triangles (scripts/make_light_meshes.py; same materials, normals
smoothed only across flat edges). At 128 x 128 a frame differs from the full meshes' by well under one grey level
on average (tests/test_light_meshes.py); rendering costs about a third. Physics never sees visual meshes, so
nothing but the pictures changes, and a replay's id names which meshes drew them (`light:<digest>` or `full`).

    swapped = use_light_meshes(env.unwrapped)   # after the scene is built; the count of shapes replaced
"""

from __future__ import annotations

import hashlib
import json
import os
from functools import lru_cache
from pathlib import Path

from pgsim.errors import CellError

LIGHT_MESH_DIR = Path(__file__).parent / "assets" / "panda_light"
MANIFEST = "manifest.json"
SOURCE_DIR = "assets/robots/panda/franka_description/meshes/visual"  # inside the mani_skill package


class MeshError(CellError, ValueError):
    """A cell id names light meshes other than these files (its frames would not be what the id says); one line,
    which the worker reports as the cell's failure."""


@lru_cache(maxsize=1)
def light_meshes() -> dict[str, str]:
    """Source file name (e.g. link3.glb) -> the light copy's path, from the manifest."""
    listing = json.loads((LIGHT_MESH_DIR / MANIFEST).read_text())  # the mesh folder's own file list, not a cell's
    return {name: str(LIGHT_MESH_DIR / name) for name in listing["files"]}


@lru_cache(maxsize=1)
def light_mesh_digest() -> str:
    """12 hex digits of the sha256 over the manifest and every light file: what `light:` means in a cell id."""
    digest = hashlib.sha256((LIGHT_MESH_DIR / MANIFEST).read_bytes())
    for name in sorted(light_meshes()):
        digest.update(Path(light_meshes()[name]).read_bytes())
    return digest.hexdigest()[:12]


def wants_light_meshes(meshes: str | None) -> bool:
    """Whether a cell's `meshes` value ("full", "light:<digest>" or absent: full) asks for the light meshes; a
    digest other than these files' stops the cell (its frames would not be what its id says)."""
    if not meshes or meshes == "full":
        return False
    digest = meshes.partition(":")[2]
    if digest != light_mesh_digest():
        raise MeshError(f"this cell's id names light meshes {digest}, but this pgsim's "
                         f"{LIGHT_MESH_DIR} are {light_mesh_digest()}: run it with the pgsim version that made the "
                         "id, or rerun the study (new meshes give new cell ids)")
    return True


def use_light_meshes(env) -> int:
    """Draw every visual shape of `env`'s scene (a built ManiSkill env, unwrapped) that is one of ManiSkill's
    Panda meshes with its light copy instead; returns how many shapes were replaced. Idempotent."""
    import sapien

    lights = light_meshes()
    swapped = 0
    for scene in env.scene.sub_scenes:
        for entity in scene.entities:
            body = entity.find_component_by_type(sapien.render.RenderBodyComponent)
            shapes = [] if body is None else body.render_shapes
            paths = [_light_file(shape, lights) for shape in shapes]
            if not any(paths):
                continue
            light = sapien.render.RenderBodyComponent()
            light.name, light.visibility, light.shading_mode = body.name, body.visibility, body.shading_mode
            for shape, path in zip(shapes, paths):
                if path is None:
                    light.attach(shape.clone())
                    continue
                copy = sapien.render.RenderShapeTriangleMesh(path, shape.scale)
                copy.local_pose, copy.name = shape.local_pose, shape.name
                light.attach(copy)
                swapped += 1
            entity.remove_component(body)
            entity.add_component(light)
    return swapped


def _light_file(shape, lights: dict[str, str]) -> str | None:
    filename = getattr(shape, "filename", None)
    if not filename or not Path(filename).parent.as_posix().endswith(SOURCE_DIR):
        return None
    return lights.get(os.path.basename(filename))
