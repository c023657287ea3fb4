"""Builds a lattice from each reference surface and prints its MeshReport figures.

    .venv/bin/python tools/mesh_quality.py [NAME ...]

Names: icosphere4, icosphere3, hollow2, warp_sphere3, teardrop4, teardrop08_4, mound4,
mound5, bunny (the Warp wheel's bunny.usd scaled to 200 mm, at 2.5 and 2 mm). With no
name, all. One line per body: cells, volume against the mesh's, Hausdorff [h], smallest
against median cell, inverted cells, pillow cells left out, build time [s].
"""

import os
import sys
import time

import numpy as np
import trimesh
import warp as wp

from voxcol import Material
from voxcol.mesh_input import MeshError, read_surface, surface_from_arrays
from voxcol.mesh_lattice import body_from_surface

HERE = os.path.dirname(os.path.abspath(__file__))
MESHES = os.path.join(HERE, "..", "scenes", "meshes")
SOFT = Material(youngs_modulus=1.0e4)


def _ico(radius=0.03):
    m = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    return surface_from_arrays(m.vertices, m.faces, name="icosphere")


def _hollow():
    o = trimesh.creation.icosphere(subdivisions=4, radius=0.03)
    i = trimesh.creation.icosphere(subdivisions=4, radius=0.022)
    return surface_from_arrays(np.vstack([o.vertices, i.vertices]),
                               np.vstack([o.faces, i.faces[:, ::-1] + len(o.vertices)]), name="hollow")


def _bunny():
    import warp.examples

    # bunny.usd is 1.62 m across in its own units: 0.125 makes it 200 mm, ears 5 mm thick
    return read_surface(os.path.join(warp.examples.get_asset_directory(), "bunny.usd"), scale=0.125)


CASES = {
    "icosphere6": (_ico, 0.006, {}),
    "icosphere4": (_ico, 0.004, {}),
    "icosphere3": (_ico, 0.003, {}),
    "hollow2": (_hollow, 0.002, {}),
    "warp_sphere3": (lambda: read_surface(os.path.join(MESHES, "warp_sphere.usd"), scale=0.025), 0.003, {}),
    "teardrop4": (lambda: read_surface(os.path.join(MESHES, "teardrop_implant.ply"), units="mm"), 0.004,
                  {"shell_layers": 1}),
    "teardrop08_4": (lambda: read_surface(os.path.join(MESHES, "teardrop_implant.ply"), units="mm", scale=0.8), 0.004,
                     {"shell_layers": 1}),
    "mound4": (lambda: read_surface(os.path.join(MESHES, "breast_mound.stl"), units="mm"), 0.004, {}),
    "mound5": (lambda: read_surface(os.path.join(MESHES, "breast_mound.stl"), units="mm"), 0.005, {}),
    "bunny2.5": (_bunny, 0.0025, {}),
    "bunny2": (_bunny, 0.002, {}),
}


def main(names):
    wp.config.quiet = True
    for name in names or list(CASES):
        make, h, kw = CASES[name]
        surface = make()
        t0 = time.perf_counter()
        try:
            r = body_from_surface(surface, h, SOFT, name="body", embed=False, **kw).mesh_report
        except MeshError as e:
            print(f"{name:13s} h {h * 1e3:.3g} mm: refused: {e.problem} ({time.perf_counter() - t0:.1f} s)", flush=True)
            continue
        print(f"{name:13s} h {h * 1e3:.3g} mm: {r.cells} cells, volume {r.volume_error:+.2%}, Hausdorff "
              f"{r.hausdorff / h:.3f} h (body->mesh {r.hausdorff_body_to_mesh / h:.3f}, mesh->body "
              f"{r.hausdorff_mesh_to_body / h:.3f}), smallest {r.min_cell_volume / r.median_cell_volume:.3f}, "
              f"{r.inverted_cells} inverted, {r.pillow_cells_removed} left out, {r.cells_eroded} eroded, "
              f"{time.perf_counter() - t0:.1f} s", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
