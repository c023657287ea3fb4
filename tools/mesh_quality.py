"""Builds a lattice from each reference surface and prints its MeshReport figures.

    .venv/bin/python tools/mesh_quality.py [--angles | --where] [NAME ...]

Names: icosphere4, icosphere3, hollow2, warp_sphere3, teardrop4, teardrop08_4, mound4,
mound5, bunny2.5, bunny2, bunny1.5, bunny1.25 (the Warp wheel's bunny.usd scaled to
200 mm, at 2.5, 2, 1.5 and 1.25 mm). With no name, all but the last two (minutes each). One line per body: cells, volume against the mesh's, Hausdorff [h], smallest
against median cell, inverted cells, pillow cells left out, build time [s]. ``--angles``: instead, each surface's histogram of the angles its edges
bend by (between their two triangles' normals), and the creases ``feature_lines`` keeps
at the case's spacing (where ``CREASE_ANGLE`` was chosen from). ``--where``: instead,
how many body triangles and mesh samples lie beyond 0.15 h and 0.5 h, by the input's
local thickness there (the bunny's misses all lie where it is under 4 h thick).
"""

import os
import sys
import time

import numpy as np
import trimesh
import warp as wp

from voxcol import Material
from voxcol.mesh_input import MeshError, read_surface, surface_from_arrays
from voxcol.mesh_lattice import CREASE_ANGLE, CREASE_MIN_LENGTH, body_from_surface, feature_lines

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
    "bunny1.5": (_bunny, 0.0015, {}),
    "bunny1.25": (_bunny, 0.00125, {}),
}


def edge_angles(surface) -> np.ndarray:
    """The angle [deg] each edge of a closed surface bends by."""
    v, t = surface.vertices, surface.triangles
    n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    f = np.tile(np.arange(len(t)), 3)
    order = np.lexsort((e[:, 1], e[:, 0]))
    f = f[order].reshape(-1, 2)  # a closed manifold: every edge's two triangles side by side
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n[f[:, 0]], n[f[:, 1]]), -1.0, 1.0)))


def angles(names):
    bins = [0, 5, 10, 15, 18, 20, 25, 30, 40, 60, 90, 180]
    for name in names or list(CASES):
        make, h, _ = CASES[name]
        surface = make()
        a = edge_angles(surface)
        chains, corners = feature_lines(surface.vertices, surface.triangles, min_length=CREASE_MIN_LENGTH * h)
        hist = np.histogram(a, bins)[0]
        print(f"{name:13s} {len(a)} edges, largest {a.max():.1f} deg; " + " ".join(
            f"[{lo},{hi}):{c}" for lo, hi, c in zip(bins[:-1], bins[1:], hist) if c) +
            f"; above {CREASE_ANGLE:g} deg: {len(chains)} chains of at least {CREASE_MIN_LENGTH:g} h, {len(corners)} corners",
            flush=True)


def local_thickness(query, points, h) -> np.ndarray:
    """Per point, twice the depth [h] of the deepest point within 1.5 h of it (a 7^3
    grid, inside by the winding number): a sheet's thickness where the point is on one."""
    g = np.linspace(-1.5, 1.5, 7)
    offsets = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    out = np.empty(len(points))
    for lo in range(0, len(points), 2000):
        p = (points[lo:lo + 2000, None, :] + h * offsets[None]).reshape(-1, 3)
        closest, _, _, inside = query.query(p)
        depth = np.where(inside, np.linalg.norm(p - closest, axis=1), 0.0).reshape(-1, len(offsets))
        out[lo:lo + 2000] = 2.0 * depth.max(axis=1) / h
    return out


def where(names):
    """Where the misses lie: the body's triangles and the mesh's samples beyond 0.15 h and
    0.5 h, counted by the input's local thickness there, against every 20th sample."""
    from voxcol.mesh_lattice import SurfaceQuery, _sample_triangles

    bins = [0, 1, 2, 3, 4, np.inf]
    labels = ["<1", "1-2", "2-3", "3-4", ">4"]
    for name in names or ["bunny2.5", "bunny2"]:
        make, h, kw = CASES[name]
        surface = make()
        body = body_from_surface(surface, h, SOFT, name="body", embed=False, **kw)
        x = body.rest_positions.numpy().astype(np.float64) + np.asarray(body.origin, dtype=np.float64)
        tris = body.outer_surface_triangles_np
        q_in = SurfaceQuery(surface.vertices, surface.triangles)
        bary = np.array([(i / 4, j / 4, (4 - i - j) / 4) for i in range(5) for j in range(5 - i)])
        points = np.einsum("kb,tbd->tkd", bary, x[tris])
        body_off = q_in.distance(points.reshape(-1, 3)).reshape(len(tris), -1).max(axis=1) / h
        samples = _sample_triangles(surface.vertices, surface.triangles)
        mesh_off = SurfaceQuery(x, tris, winding=False).distance(samples) / h
        rows = [("body triangles", points.mean(axis=1), body_off), ("mesh samples", samples, mesh_off)]
        for what, at, off in rows:
            for bar in (0.15, 0.5):
                t = local_thickness(q_in, at[off > bar], h)
                counts = np.histogram(t, bins)[0]
                print(f"{name:13s} {what} beyond {bar:g} h: {int((off > bar).sum())} of {len(off)}; by the local "
                      "thickness [h]: " + " ".join(f"{lab}:{c}" for lab, c in zip(labels, counts)), flush=True)
        counts = np.histogram(local_thickness(q_in, samples[::20], h), bins)[0]
        print(f"{name:13s} every 20th mesh sample ({len(samples[::20])}): "
              + " ".join(f"{lab}:{c}" for lab, c in zip(labels, counts)), flush=True)


def main(names):
    wp.config.quiet = True
    if names and names[0] == "--angles":
        return angles(names[1:])
    if names and names[0] == "--where":
        return where(names[1:])
    for name in names or [n for n in CASES if n not in ("bunny1.5", "bunny1.25")]:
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
