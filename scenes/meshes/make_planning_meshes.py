"""Makes the planning scene's two meshes (run from the repository root):

    .venv/bin/python scenes/meshes/make_planning_meshes.py

breast_mound.stl  tissue over the chest wall, in millimetres: a surface of revolution
                  about z of a disc of radius 80 mm and 25 mm thick, its rim rounded by
                  two 10 mm fillets, under a dome 30 mm high over radius 60 mm
                  (z = 25 + 30 (1 - (r/60)^2)^1.5); the chest wall is its flat bottom z = 0.
                  The planning scene scales the implant by 0.8 so that
                  the tissue over its shoulder stays several cells thick. (Rounded: the lattice builder needs a surface whose edges curve over
                  about two cells or more, see voxcol.mesh_lattice.)
teardrop_implant.ply  an anatomical implant, in millimetres: an oblate ellipsoid
                  100 mm wide and 50 mm in projection (semi-axes 50, 50, 25) whose upper
                  pole (+y) thins and whose lower pole fills: z scaled by
                  1 - 0.25 (y/50 + 1)/2 and y pushed down by 3 (1 - (y/50)^2) mm, so
                  the projection peaks below the centre, as catalogues' teardrops do;
                  its lowest point on the chest wall (z = 0).
Both are closed, oriented outward, and small (trimesh writes them; a few hundred kB).
"""

from pathlib import Path

import numpy as np
import trimesh

HERE = Path(__file__).resolve().parent


def mound() -> trimesh.Trimesh:
    t = np.linspace(0.0, 0.5 * np.pi, 9)
    bottom_fillet = np.stack([70.0 + 10.0 * np.sin(t), 10.0 - 10.0 * np.cos(t)], axis=1)  # (70, 0) -> (80, 10)
    top_fillet = np.stack([70.0 + 10.0 * np.cos(t), 15.0 + 10.0 * np.sin(t)], axis=1)  # (80, 15) -> (70, 25)
    r = np.linspace(60.0, 0.0, 31)
    dome = np.stack([r, 25.0 + 30.0 * (1.0 - (r / 60.0) ** 2) ** 1.5], axis=1)
    profile = np.concatenate([[[0.0, 0.0]], bottom_fillet, top_fillet, [[65.0, 25.0]], dome])
    m = trimesh.creation.revolve(profile, sections=72)
    m.merge_vertices()
    if m.volume < 0:
        m.invert()
    return m


def teardrop() -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    v = m.vertices * np.array([50.0, 50.0, 25.0])
    y = v[:, 1] / 50.0
    v[:, 2] *= 1.0 - 0.25 * (y + 1.0) / 2.0
    v[:, 1] -= 3.0 * (1.0 - y ** 2)
    v[:, 2] -= v[:, 2].min()  # resting on z = 0
    return trimesh.Trimesh(v, m.faces, process=True)


if __name__ == "__main__":
    a = mound()
    b = teardrop()
    assert a.is_watertight and b.is_watertight
    a.export(HERE / "breast_mound.stl")
    b.export(HERE / "teardrop_implant.ply")
    print(f"breast_mound.stl: {len(a.faces)} triangles, {a.volume / 1e3:.1f} ml, extent {a.extents}")
    print(f"teardrop_implant.ply: {len(b.faces)} triangles, {b.volume / 1e3:.1f} ml, extent {b.extents}")
