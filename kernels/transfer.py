"""The multigrid's transfers between levels with scalar weights (``voxcol.implicit.multigrid``).

The trilinear prolongation P and its transpose R hold a weight w times the identity
in every block. Stored as block-sparse rows of 3x3 blocks, a product reads 36 bytes a
block where these kernels read 4 (the same offsets and columns, the weights alone),
and computes the same numbers: a block's product (w I) x is w x_c plus two products
by zero, which add nothing (but the sign of a zero). Compiled without floating-point
contraction (``fuse_fp``): a fused s + w x_c would round once where the block form
rounds w x_c first, and the V-cycle would no longer be the one it replaces.
"""

import warp as wp

wp.set_module_options({"enable_backward": False, "fuse_fp": False})


@wp.func
def weighted_row(i: int, offsets: wp.array(dtype=wp.int32), columns: wp.array(dtype=wp.int32),
                 weights: wp.array(dtype=float), x: wp.array(dtype=wp.vec3)) -> wp.vec3:
    s = wp.vec3(0.0)
    for k in range(offsets[i], offsets[i + 1]):
        s = s + weights[k] * x[columns[k]]
    return s


@wp.kernel
def weighted_product(offsets: wp.array(dtype=wp.int32), columns: wp.array(dtype=wp.int32),
                     weights: wp.array(dtype=float), x: wp.array(dtype=wp.vec3), y: wp.array(dtype=wp.vec3),
                     first: int):
    """y = R x, rows from ``first`` (the restriction)."""
    i = wp.tid() + first
    y[i] = weighted_row(i, offsets, columns, weights, x)


@wp.kernel
def weighted_product_add(offsets: wp.array(dtype=wp.int32), columns: wp.array(dtype=wp.int32),
                         weights: wp.array(dtype=float), x: wp.array(dtype=wp.vec3), y: wp.array(dtype=wp.vec3),
                         first: int):
    """y += P x, rows from ``first`` (the prolongation of the coarse correction)."""
    i = wp.tid() + first
    y[i] = y[i] + weighted_row(i, offsets, columns, weights, x)
