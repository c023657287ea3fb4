"""Surface geometry on the device: outward vertex normals of a body's surface, and the
closest point of a triangle to a point (shared by the surface contact rule and the
point-triangle finder)."""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def accumulate_vertex_normals(
    positions: wp.array(dtype=wp.vec3),
    triangles: wp.array2d(dtype=wp.int32),
    normals: wp.array(dtype=wp.vec3),
):
    """Adds each triangle's area vector (2 * area * unit normal) [m^2] to its corners.

    The triangles are outward counter-clockwise, so the sums are area-weighted
    outward normals; ``normals`` must be zeroed first and is left unnormalised
    (consumers normalise: a length-0 sum marks a vertex off the surface).
    """
    t = wp.tid()
    i = triangles[t, 0]
    j = triangles[t, 1]
    k = triangles[t, 2]
    xi = positions[i]
    n = wp.cross(positions[j] - xi, positions[k] - xi)
    wp.atomic_add(normals, i, n)
    wp.atomic_add(normals, j, n)
    wp.atomic_add(normals, k, n)


# Regions of a triangle's closest point (``closest_on_triangle``).
REGION_FACE = wp.constant(0)
REGION_EDGE = wp.constant(1)  # + k: the edge opposite corner k
REGION_VERTEX = wp.constant(4)  # + k: corner k


@wp.func
def closest_on_triangle(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
    """Barycentric weights of the point of triangle (a, b, c) closest to p and its
    region: REGION_FACE, REGION_EDGE + k (the edge opposite corner k) or
    REGION_VERTEX + k (Ericson, Real-Time Collision Detection 5.1.5)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return wp.vec3(1.0, 0.0, 0.0), REGION_VERTEX + 0
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return wp.vec3(0.0, 1.0, 0.0), REGION_VERTEX + 1
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return wp.vec3(1.0 - v, v, 0.0), REGION_EDGE + 2
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return wp.vec3(0.0, 0.0, 1.0), REGION_VERTEX + 2
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return wp.vec3(1.0 - w, 0.0, w), REGION_EDGE + 1
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return wp.vec3(0.0, 1.0 - w, w), REGION_EDGE + 0
    den = 1.0 / (va + vb + vc)
    v = vb * den
    w = vc * den
    return wp.vec3(1.0 - v - w, v, w), REGION_FACE


@wp.func
def triangle_distance_sq(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> float:
    w, region = closest_on_triangle(p, a, b, c)
    return wp.length_sq(p - (w[0] * a + w[1] * b + w[2] * c))
