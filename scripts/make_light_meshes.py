"""Write the audit's light Panda meshes: ManiSkill's Panda visual meshes with a tenth of their triangles.

    .venv/bin/pip install fast-simplification==0.2.0 && .venv/bin/python scripts/make_light_meshes.py

On a CPU machine SAPIEN renders through lavapipe, where the Panda's 135k visual triangles are most of a frame's
cost (~48 of ~62 ms at 128 x 128). At the audit's frame size the decimated copies are the same picture (see
workers/envs/light_meshes.py and tests/test_light_meshes.py), so the audit renders with them by default
(`audit.meshes: light`). The files are committed, not made at run time: a cell id names their digest, and the
bits of a decimation could differ between builds of the simplifier. Rerun this only when ManiSkill's meshes
change; the manifest records the sha256 of each source file and of its light copy.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

KEEP = 0.10  # the share of triangles kept (5% left visible blotches on the black trim at 256 px)
MIN_FACES = 200  # smaller parts (the fingers' pads) stay as they are
CREASE_DEGREES = 30.0  # normals are smoothed only across edges flatter than this (CAD meshes have sharp edges)


def main() -> None:
    import fast_simplification
    import mani_skill
    import trimesh

    from pgsim.workers.envs.light_meshes import LIGHT_MESH_DIR, MANIFEST, SOURCE_DIR

    source_dir = Path(mani_skill.__file__).parent / SOURCE_DIR
    LIGHT_MESH_DIR.mkdir(parents=True, exist_ok=True)
    manifest = {"keep": KEEP, "min_faces": MIN_FACES, "crease_degrees": CREASE_DEGREES,
                "mani_skill": mani_skill.__version__, "files": {}}
    for path in sorted(source_dir.glob("*.glb")):
        scene = trimesh.load(path, force="scene")
        light = trimesh.Scene()
        before = after = 0
        for name, geometry in scene.geometry.items():
            mesh = geometry.copy()
            # CAD exports give every triangle its own vertices; the simplifier needs them shared
            mesh.merge_vertices(merge_tex=True, merge_norm=True)
            before += len(mesh.faces)
            if len(mesh.faces) > MIN_FACES:
                points, faces = fast_simplification.simplify(mesh.vertices.astype(np.float32),
                                                             mesh.faces.astype(np.int32), target_reduction=1 - KEEP)
                mesh = trimesh.graph.smooth_shade(trimesh.Trimesh(points, faces, process=False),
                                                  angle=np.radians(CREASE_DEGREES))
                mesh.visual = trimesh.visual.TextureVisuals(material=geometry.visual.material)
            after += len(mesh.faces)
            for node in scene.graph.geometry_nodes[name]:
                transform, _ = scene.graph[node]
                light.add_geometry(mesh, node_name=node, geom_name=name, transform=transform)
        target = LIGHT_MESH_DIR / path.name
        light.export(target, include_normals=True)
        manifest["files"][path.name] = {"source_sha256": _sha256(path), "sha256": _sha256(target),
                                        "faces": before, "light_faces": after}
        print(f"{path.name:<11} {before:6d} -> {after:5d} triangles")
    (LIGHT_MESH_DIR / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


if __name__ == "__main__":
    main()
