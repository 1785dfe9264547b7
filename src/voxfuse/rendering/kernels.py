"""Numba CPU kernels for the hot path: trilinear lookup (forward and scatter backward) and ray
marching through an occupancy grid. Each has a plain PyTorch/NumPy reference in the module that
uses it, and tests compare the two. Kernels compile on first call (cached on disk), never at import.

Grids are channels-last ``[X, Y, Z, C]`` float arrays with values on vertices; coordinates are
continuous vertex coordinates (see :func:`voxfuse.conventions.grid_vertex_coords`).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .. import numba_setup  # noqa: F401  (numba's threading layer)

_JIT = dict(cache=True, nogil=True)


@nb.njit(inline="always")
def _corner(u, n):
    """Lower vertex index and fraction for coordinate ``u`` clamped into ``[0, n - 1]``."""
    if u < 0.0:
        u = 0.0
    hi = n - 1
    if u > hi:
        u = hi
    i0 = int(np.floor(u))
    if i0 > hi - 1:
        i0 = hi - 1
    if i0 < 0:
        i0 = 0
    return i0, u - i0


@nb.njit(inline="always")
def _cell_weights(coords, n, nx, ny, nz):
    """Lower corner ``(i, j, k)`` of point ``n`` and its 8 trilinear weights ``w_abc`` (a, b, c: the
    x, y, z offsets), ``w = prod (f or 1 - f)`` per axis."""
    i, fx = _corner(coords[n, 0], nx)
    j, fy = _corner(coords[n, 1], ny)
    k, fz = _corner(coords[n, 2], nz)
    gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
    return (i, j, k, gx * gy * gz, gx * gy * fz, gx * fy * gz, gx * fy * fz,
            fx * gy * gz, fx * gy * fz, fx * fy * gz, fx * fy * fz)


@nb.njit(parallel=True, **_JIT)
def trilinear_forward(grid, coords, out):
    """``out[n] = sum_corners w_c grid[corner]`` with ``w = prod (f or 1 - f)`` per axis, for the
    first ``out.shape[1]`` channels of the grid."""
    nx, ny, nz = grid.shape[0], grid.shape[1], grid.shape[2]
    nc = out.shape[1]
    for n in nb.prange(coords.shape[0]):
        i, j, k, w000, w001, w010, w011, w100, w101, w110, w111 = _cell_weights(coords, n, nx, ny, nz)
        for c in range(nc):
            out[n, c] = (
                w000 * grid[i, j, k, c] + w001 * grid[i, j, k + 1, c]
                + w010 * grid[i, j + 1, k, c] + w011 * grid[i, j + 1, k + 1, c]
                + w100 * grid[i + 1, j, k, c] + w101 * grid[i + 1, j, k + 1, c]
                + w110 * grid[i + 1, j + 1, k, c] + w111 * grid[i + 1, j + 1, k + 1, c]
            )


@nb.njit(parallel=True, fastmath=True, **_JIT)
def trilinear_linear_relu(grid, coords, weight_t, bias, row_term, rows, out, first3):
    """Inference fusion of a lookup and a decoder's first layer: ``f = trilinear(grid, coords[n])``
    (all C channels), ``first3[n] = f[:3]`` and ``out[n] = relu(weight_t^T f + bias + row_term[rows[n]])``
    (``weight_t`` ``[C, W]``, ``row_term`` ``[n_rows, W]``, e.g. a per-ray direction term). No
    gradient; the reference is the same lookup and ``torch.nn.Linear`` (tests compare them).
    Samples go in blocks of 256 with one local accumulator row, which the compiler vectorises."""
    nx, ny, nz, nc = grid.shape
    width = out.shape[1]
    n_samples = coords.shape[0]
    for b in nb.prange((n_samples + 255) // 256):
        acc = np.empty(width, np.float32)
        for n in range(b * 256, min(n_samples, (b + 1) * 256)):
            i, j, k, w000, w001, w010, w011, w100, w101, w110, w111 = _cell_weights(coords, n, nx, ny, nz)
            row = rows[n]
            for q in range(width):
                acc[q] = bias[q] + row_term[row, q]
            for c in range(nc):
                f = np.float32(
                    w000 * grid[i, j, k, c] + w001 * grid[i, j, k + 1, c]
                    + w010 * grid[i, j + 1, k, c] + w011 * grid[i, j + 1, k + 1, c]
                    + w100 * grid[i + 1, j, k, c] + w101 * grid[i + 1, j, k + 1, c]
                    + w110 * grid[i + 1, j + 1, k, c] + w111 * grid[i + 1, j + 1, k + 1, c]
                )
                if c < 3:
                    first3[n, c] = f
                for q in range(width):
                    acc[q] += f * weight_t[c, q]
            for q in range(width):
                out[n, q] = max(acc[q], np.float32(0.0))


@nb.njit(**_JIT)
def trilinear_backward(grad_out, coords, grad_grid, touched):
    """Scatter ``grad_out`` into the first ``grad_out.shape[1]`` channels of ``grad_grid`` with the
    forward weights (serial: no write races).

    ``touched[i, j, k]`` is set to 1 for every vertex that received a gradient, so an optimiser
    can update (and re-zero) only those.
    """
    nx, ny, nz = grad_grid.shape[0], grad_grid.shape[1], grad_grid.shape[2]
    nc = grad_out.shape[1]
    for n in range(coords.shape[0]):
        i, fx = _corner(coords[n, 0], nx)
        j, fy = _corner(coords[n, 1], ny)
        k, fz = _corner(coords[n, 2], nz)
        gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
        for di in range(2):
            wx = fx if di else gx
            for dj in range(2):
                wy = fy if dj else gy
                for dk in range(2):
                    w = wx * wy * (fz if dk else gz)
                    touched[i + di, j + dj, k + dk] = 1
                    for c in range(nc):
                        grad_grid[i + di, j + dj, k + dk, c] += w * grad_out[n, c]


@nb.njit(parallel=True, **_JIT)
def trilinear_backward_coords(grid, coords, grad_out, grad_coords):
    """Gradient of ``sum_c grad_out[n, c] * out[n, c]`` with respect to the vertex coordinates.

    ``d out / d u_x = sum_{b,c} w_b(y) w_c(z) (grid[i+1, j+b, k+c] - grid[i, j+b, k+c])`` (and the
    same for y, z); zero along an axis where the coordinate lies outside ``[0, n - 1]`` (clamped).
    Example: a grid whose value is the x index has ``d out / d u_x = 1`` everywhere inside.
    """
    nx, ny, nz = grid.shape[0], grid.shape[1], grid.shape[2]
    nc = grad_out.shape[1]
    for n in nb.prange(coords.shape[0]):
        i, fx = _corner(coords[n, 0], nx)
        j, fy = _corner(coords[n, 1], ny)
        k, fz = _corner(coords[n, 2], nz)
        gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
        sx, sy, sz = 0.0, 0.0, 0.0
        for c in range(nc):
            go = grad_out[n, c]
            v000, v001, v010, v011 = grid[i, j, k, c], grid[i, j, k + 1, c], grid[i, j + 1, k, c], grid[i, j + 1, k + 1, c]
            v100, v101, v110, v111 = grid[i + 1, j, k, c], grid[i + 1, j, k + 1, c], grid[i + 1, j + 1, k, c], grid[i + 1, j + 1, k + 1, c]
            sx += go * (gy * gz * (v100 - v000) + gy * fz * (v101 - v001) + fy * gz * (v110 - v010) + fy * fz * (v111 - v011))
            sy += go * (gx * gz * (v010 - v000) + gx * fz * (v011 - v001) + fx * gz * (v110 - v100) + fx * fz * (v111 - v101))
            sz += go * (gx * gy * (v001 - v000) + gx * fy * (v011 - v010) + fx * gy * (v101 - v100) + fx * fy * (v111 - v110))
        u = coords[n]
        grad_coords[n, 0] = sx if 0.0 <= u[0] <= nx - 1 else 0.0
        grad_coords[n, 1] = sy if 0.0 <= u[1] <= ny - 1 else 0.0
        grad_coords[n, 2] = sz if 0.0 <= u[2] <= nz - 1 else 0.0


@nb.njit(inline="always")
def _reciprocal(d):
    """``1 / d``, or 0 for a direction component parallel to the axis (``|d| <= 1e-12``)."""
    return 1.0 / d if abs(d) > 1e-12 else 0.0


@nb.njit(inline="always")
def _clip_to_slab(o, inv, lo, hi, t0, t1):
    """``[t0, t1]`` clipped to the slab ``lo <= o + t d <= hi`` of one axis (``inv = 1 / d``, 0 when
    the ray is parallel to the slab); an empty result has ``t1 < t0``."""
    if inv == 0.0:
        return (t0, t1) if lo <= o <= hi else (1.0, 0.0)
    ta, tb = (lo - o) * inv, (hi - o) * inv
    if ta > tb:
        ta, tb = tb, ta
    return max(t0, ta), min(t1, tb)


@nb.njit(inline="always")
def _ray_setup(origins, dirs, r, lo, hi, near, far):
    """Ray ``r`` in float64: origin, reciprocal direction (see :func:`_reciprocal`) and the part
    ``[t0, t1]`` of ``[near, far]`` inside the box ``[lo, hi]`` (slab method; empty: ``t1 <= t0``)."""
    ox, oy, oz = np.float64(origins[r, 0]), np.float64(origins[r, 1]), np.float64(origins[r, 2])
    ix = _reciprocal(np.float64(dirs[r, 0]))
    iy = _reciprocal(np.float64(dirs[r, 1]))
    iz = _reciprocal(np.float64(dirs[r, 2]))
    t0, t1 = _clip_to_slab(ox, ix, lo[0], hi[0], near, far)
    t0, t1 = _clip_to_slab(oy, iy, lo[1], hi[1], t0, t1)
    t0, t1 = _clip_to_slab(oz, iz, lo[2], hi[2], t0, t1)
    return ox, oy, oz, ix, iy, iz, t0, t1


@nb.njit(inline="always")
def _softplus(x):
    return x if x > 20.0 else np.log1p(np.exp(x))


@nb.njit(inline="always")
def _density_at(raw, u, v, w, shift, inv_unit):
    """``softplus(trilinear(raw, (u, v, w)) + shift) / unit`` at vertex coordinates ``(u, v, w)``."""
    nx, ny, nz = raw.shape
    i, fx = _corner(u, nx)
    j, fy = _corner(v, ny)
    k, fz = _corner(w, nz)
    gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
    val = (
        gx * (gy * (gz * raw[i, j, k] + fz * raw[i, j, k + 1]) + fy * (gz * raw[i, j + 1, k] + fz * raw[i, j + 1, k + 1]))
        + fx * (gy * (gz * raw[i + 1, j, k] + fz * raw[i + 1, j, k + 1]) + fy * (gz * raw[i + 1, j + 1, k] + fz * raw[i + 1, j + 1, k + 1]))
    )
    return _softplus(val + shift) * inv_unit


@nb.njit(inline="always")
def _exit_along(o, inv, lo, cell, c, bshift, d):
    """Distance at which a ray (origin ``o``, ``inv = 1 / d`` along one axis) leaves, along that
    axis, the ``2 d - 1`` blocks of ``2^bshift`` cells centred on the block holding cell ``c``
    (block indices ``b - d + 1 .. b + d - 1``); 1e30 for a parallel ray."""
    b = c >> bshift
    if inv > 0.0:
        return (lo + ((b + d) << bshift) * cell - o) * inv
    if inv < 0.0:
        return (lo + ((b - d + 1) << bshift) * cell - o) * inv
    return 1e30


@nb.njit(inline="always")
def _after_empty_block(m, ox, oy, oz, ix, iy, iz, lo, cell, ci, cj, ck, bshift, d, near, step, offset):
    """Lattice index to continue from when sample ``m`` lies in a block of ``(2^bshift)^3`` cells
    (the block holding cell ``(ci, cj, ck)``) at chessboard distance ``d >= 1`` from the nearest
    occupied block (:func:`voxfuse.rendering.sampling.block_distances`): the cube of ``(2 d - 1)^3``
    blocks centred on it is empty, so the march continues from the last sample at or before the
    ray's exit from that cube, and at least ``m + 1``. Every sample skipped lies a whole step before
    the exit, so inside the empty cube. ``ix, iy, iz``: the reciprocal direction (:func:`_ray_setup`)."""
    t_exit = min(_exit_along(ox, ix, lo[0], cell[0], ci, bshift, d), _exit_along(oy, iy, lo[1], cell[1], cj, bshift, d),
                 _exit_along(oz, iz, lo[2], cell[2], ck, bshift, d))
    return max(m + 1, int(np.floor((t_exit - near) / step - offset)))


@nb.njit(inline="always")
def _march_visible_one(r, origins, dirs, offsets, lo, hi, occ, blocks, bshift, cell, step, near, far,
                       raw, glo, gvox, shift, unit, threshold, out_t, out_alpha):
    """Like :func:`_march_one`, keeping only samples whose compositing weight
    ``w = T alpha``, ``alpha = 1 - exp(-sigma step)``, reaches ``threshold`` (their t and alpha are
    written to ``out_t[r]`` and ``out_alpha[r]``), and stopping once ``T < threshold`` (after which
    no weight can reach it). ``T`` counts every sample in an occupied cell, kept or not. Inlined
    into the parallel loop (measured 12 % faster than a call per ray)."""
    ox, oy, oz, ix, iy, iz, t0, t1 = _ray_setup(origins, dirs, r, lo, hi, near, far)
    if t1 <= t0:
        return 0
    dx, dy, dz = np.float64(dirs[r, 0]), np.float64(dirs[r, 1]), np.float64(dirs[r, 2])
    gx, gy, gz = occ.shape
    # Occupancy-cell and density-vertex coordinates are affine in t: a + t b.
    ax, ay, az = (ox - lo[0]) / cell[0], (oy - lo[1]) / cell[1], (oz - lo[2]) / cell[2]
    bx, by, bz = dx / cell[0], dy / cell[1], dz / cell[2]
    a2x, a2y, a2z = (ox - glo[0]) / gvox, (oy - glo[1]) / gvox, (oz - glo[2]) / gvox
    b2x, b2y, b2z = dx / gvox, dy / gvox, dz / gvox
    inv_unit = 1.0 / unit
    count = 0
    trans = 1.0
    m = int(np.ceil((t0 - near) / step - offsets[r]))
    while trans >= threshold:
        t = near + (m + offsets[r]) * step
        if t > t1:
            break
        if t >= t0:
            ci = min(max(int(ax + t * bx), 0), gx - 1)
            cj = min(max(int(ay + t * by), 0), gy - 1)
            ck = min(max(int(az + t * bz), 0), gz - 1)
            d = np.int64(blocks[ci >> bshift, cj >> bshift, ck >> bshift])
            if d:
                m = _after_empty_block(m, ox, oy, oz, ix, iy, iz, lo, cell, ci, cj, ck, bshift, d, near, step, offsets[r])
                continue
            if occ[ci, cj, ck]:
                sigma = _density_at(raw, a2x + t * b2x, a2y + t * b2y, a2z + t * b2z, shift, inv_unit)
                alpha = 1.0 - np.exp(-sigma * step)
                if trans * alpha >= threshold:
                    out_t[r, count] = t
                    out_alpha[r, count] = alpha
                    count += 1
                trans *= 1.0 - alpha
        m += 1
    return count


@nb.njit(parallel=True, **_JIT)
def march_visible(origins, dirs, offsets, lo, hi, occ, blocks, bshift, cell, step, near, far,
                  raw, glo, gvox, shift, unit, threshold, buffer_t, buffer_alpha, counts):
    """One pass: ray ``r`` writes its kept samples' distances and opacities to
    ``buffer_t[r, :counts[r]]`` and ``buffer_alpha[r, :counts[r]]`` (``[n_rays, max samples per
    ray]``); :func:`pack_rows` then packs them."""
    for r in nb.prange(origins.shape[0]):
        counts[r] = _march_visible_one(r, origins, dirs, offsets, lo, hi, occ, blocks, bshift, cell, step, near, far,
                                       raw, glo, gvox, shift, unit, threshold, buffer_t, buffer_alpha)


@nb.njit(inline="always")
def _ray_corner(ox, oy, oz, dx, dy, dz, t, nx, ny, nz):
    """Lower corner ``(i, j, k)`` and float32 fractions of the point at ``(o + t d)`` in vertex
    coordinates (``o`` and ``d`` already in vertex units), clamped into the grid as :func:`_corner`."""
    f32 = np.float32
    u = min(max(f32(ox + t * dx), f32(0.0)), f32(nx - 1))
    v = min(max(f32(oy + t * dy), f32(0.0)), f32(ny - 1))
    w = min(max(f32(oz + t * dz), f32(0.0)), f32(nz - 1))
    i, j, k = min(int(u), nx - 2), min(int(v), ny - 2), min(int(w), nz - 2)
    return i, j, k, u - f32(i), v - f32(j), w - f32(k)


@nb.njit(parallel=True, **_JIT)
def deferred_sums(buffer_t, buffer_alpha, counts, origins, dirs, grid, glo, gvox, out_feat, out_opacity, out_depth):
    """Deferred shading's per-ray sums straight from :func:`march_visible`'s rows (no packing):
    over the kept samples ``q`` of ray ``r``, ``w_q = alpha_q prod_{p<q} (1 - alpha_p)`` (as
    :func:`weights_from_alphas`), ``out_opacity[r] = sum w``, ``out_depth[r] = sum w t`` and
    ``out_feat[r] = sum w F(x_q) / sum w`` (0 for a ray without weight), ``F`` trilinear in ``grid``
    ``[X, Y, Z, C]`` at ``x_q = o + t_q d``. The reference is the packed path (march, weights,
    lookup, per-ray sums; tests compare them). Rays go in blocks of 256 with one float32
    accumulator row (measured about 20 % faster than summing into ``out_feat``)."""
    nx, ny, nz, nc = grid.shape
    n_rays = counts.shape[0]
    inv_gvox = 1.0 / gvox
    for b in nb.prange((n_rays + 255) // 256):
        acc = np.empty(nc, np.float32)
        for r in range(b * 256, min(n_rays, (b + 1) * 256)):
            for c in range(nc):
                acc[c] = 0.0
            trans, total, depth = np.float32(1.0), np.float32(0.0), np.float32(0.0)
            # the ray in vertex units: x = o + t d with o = (origin - glo) / gvox, d = dir / gvox
            ox = np.float32((origins[r, 0] - glo[0]) * inv_gvox)
            oy = np.float32((origins[r, 1] - glo[1]) * inv_gvox)
            oz = np.float32((origins[r, 2] - glo[2]) * inv_gvox)
            dx, dy, dz = np.float32(dirs[r, 0] * inv_gvox), np.float32(dirs[r, 1] * inv_gvox), np.float32(dirs[r, 2] * inv_gvox)
            for q in range(counts[r]):
                t, alpha = buffer_t[r, q], buffer_alpha[r, q]
                w = trans * alpha
                trans *= np.float32(1.0) - alpha
                total += w
                depth += w * t
                i, j, k, fx, fy, fz = _ray_corner(ox, oy, oz, dx, dy, dz, t, nx, ny, nz)
                gx, gy, gz = np.float32(1.0) - fx, np.float32(1.0) - fy, np.float32(1.0) - fz
                w000, w001, w010, w011 = w * gx * gy * gz, w * gx * gy * fz, w * gx * fy * gz, w * gx * fy * fz
                w100, w101, w110, w111 = w * fx * gy * gz, w * fx * gy * fz, w * fx * fy * gz, w * fx * fy * fz
                for c in range(nc):
                    acc[c] += (w000 * grid[i, j, k, c] + w001 * grid[i, j, k + 1, c]
                               + w010 * grid[i, j + 1, k, c] + w011 * grid[i, j + 1, k + 1, c]
                               + w100 * grid[i + 1, j, k, c] + w101 * grid[i + 1, j, k + 1, c]
                               + w110 * grid[i + 1, j + 1, k, c] + w111 * grid[i + 1, j + 1, k + 1, c])
            scale = np.float32(1.0) / total if total > 0.0 else np.float32(0.0)
            for c in range(nc):
                out_feat[r, c] = acc[c] * scale
            out_opacity[r] = total
            out_depth[r] = depth


@nb.njit(parallel=True, **_JIT)
def sample_positions(origins, dirs, t, counts, starts, out):
    """``out[i] = origins[r] + t[i] dirs[r]`` for the packed samples ``starts[r] : starts[r] + counts[r]`` of ray ``r``."""
    for r in nb.prange(origins.shape[0]):
        for i in range(starts[r], starts[r] + counts[r]):
            for a in range(3):
                out[i, a] = origins[r, a] + t[i] * dirs[r, a]


@nb.njit(parallel=True, **_JIT)
def weights_from_alphas(alpha, counts, starts, out):
    """``out[i] = alpha_i prod_{j < i} (1 - alpha_j)`` over the packed samples of each ray (rays
    ``r`` own ``starts[r] : starts[r] + counts[r]``). Example: alphas (0.5, 0.5) -> (0.5, 0.25)."""
    for r in nb.prange(counts.shape[0]):
        trans = 1.0
        for i in range(starts[r], starts[r] + counts[r]):
            out[i] = trans * alpha[i]
            trans *= 1.0 - alpha[i]


@nb.njit(parallel=True, **_JIT)
def pack_rows(buffer, counts, starts, out):
    """``out[starts[r] : starts[r] + counts[r]] = buffer[r, :counts[r]]``."""
    for r in nb.prange(buffer.shape[0]):
        for q in range(counts[r]):
            out[starts[r] + q] = buffer[r, q]


@nb.njit(inline="always")
def _march_one(r, origins, dirs, offsets, lo, hi, occ, blocks, bshift, cell, step, near, far, out_t, write, base):
    """March ray ``r``; count samples (write=False) or store their t from index ``base``. Empty
    blocks (``blocks[b]``, their distance to the nearest occupied block, above 0) are crossed in one
    step with the empty blocks around them."""
    ox, oy, oz, ix, iy, iz, t0, t1 = _ray_setup(origins, dirs, r, lo, hi, near, far)
    if t1 <= t0:
        return 0
    dx, dy, dz = np.float64(dirs[r, 0]), np.float64(dirs[r, 1]), np.float64(dirs[r, 2])
    count = 0
    gx, gy, gz = occ.shape
    ax, ay, az = (ox - lo[0]) / cell[0], (oy - lo[1]) / cell[1], (oz - lo[2]) / cell[2]  # cell coordinates a + t b
    bx, by, bz = dx / cell[0], dy / cell[1], dz / cell[2]
    # Samples sit on a per-ray lattice t = near + (m + offset) * step, so neighbouring rays agree.
    m = int(np.ceil((t0 - near) / step - offsets[r]))
    while True:
        t = near + (m + offsets[r]) * step
        if t > t1:
            break
        if t >= t0:
            ci = min(max(int(ax + t * bx), 0), gx - 1)
            cj = min(max(int(ay + t * by), 0), gy - 1)
            ck = min(max(int(az + t * bz), 0), gz - 1)
            d = np.int64(blocks[ci >> bshift, cj >> bshift, ck >> bshift])
            if d:
                m = _after_empty_block(m, ox, oy, oz, ix, iy, iz, lo, cell, ci, cj, ck, bshift, d, near, step, offsets[r])
                continue
            if occ[ci, cj, ck]:
                if write:
                    out_t[base + count] = t
                count += 1
        m += 1
    return count


@nb.njit(parallel=True, **_JIT)
def march_count(origins, dirs, offsets, lo, hi, occ, blocks, bshift, cell, step, near, far, counts):
    dummy = np.empty(0, np.float32)
    for r in nb.prange(origins.shape[0]):
        counts[r] = _march_one(r, origins, dirs, offsets, lo, hi, occ, blocks, bshift, cell, step, near, far, dummy, False, 0)


@nb.njit(parallel=True, **_JIT)
def march_fill(origins, dirs, offsets, lo, hi, occ, blocks, bshift, cell, step, near, far, starts, out_t):
    for r in nb.prange(origins.shape[0]):
        _march_one(r, origins, dirs, offsets, lo, hi, occ, blocks, bshift, cell, step, near, far, out_t, True, starts[r])


@nb.njit(parallel=True, **_JIT)
def adam_update_rows(param, grad, m, v, rows, lr, beta1, beta2, eps, bc1, bc2):
    """Adam on the listed rows of ``[V, C]`` arrays, then zero their gradient.

    ``m = b1 m + (1 - b1) g``; ``v = b2 v + (1 - b2) g^2``;
    ``p -= lr[c] * (m / bc1) / (sqrt(v / bc2) + eps)`` with ``bc = 1 - b^step``.
    """
    nc = param.shape[1]
    for q in nb.prange(rows.shape[0]):
        r = rows[q]
        for c in range(nc):
            g = grad[r, c]
            mm = beta1 * m[r, c] + (1.0 - beta1) * g
            vv = beta2 * v[r, c] + (1.0 - beta2) * g * g
            m[r, c] = mm
            v[r, c] = vv
            param[r, c] -= lr[c] * (mm / bc1) / (np.sqrt(vv / bc2) + eps)
            grad[r, c] = 0.0


@nb.njit(parallel=True, **_JIT)
def smoothness_step_rows(grid, rows, rate, step):
    """One explicit step down the squared total variation at the listed vertices (flat indices over
    ``X * Y * Z``) of the C-contiguous ``[X, Y, Z, C]`` grid: ``grid[v] -= rate * sum_{n in N6(v)} (grid[v] -
    grid[n])``, the gradient with respect to ``grid[v]`` of ``1/2 sum over grid edges (u, n) of
    |grid[u] - grid[n]|^2`` (neighbours outside the grid are left out). Every step is computed from
    the grid before any vertex moves (``step`` is ``[len(rows), C]`` scratch), so the result does not
    depend on the order of ``rows``; other vertices are untouched."""
    nx, ny, nz, nc = grid.shape
    for q in nb.prange(rows.shape[0]):
        r = rows[q]
        i = r // (ny * nz)
        j = (r // nz) % ny
        k = r % nz
        for c in range(nc):
            g = grid[i, j, k, c]
            acc = 0.0
            if i > 0:
                acc += g - grid[i - 1, j, k, c]
            if i < nx - 1:
                acc += g - grid[i + 1, j, k, c]
            if j > 0:
                acc += g - grid[i, j - 1, k, c]
            if j < ny - 1:
                acc += g - grid[i, j + 1, k, c]
            if k > 0:
                acc += g - grid[i, j, k - 1, c]
            if k < nz - 1:
                acc += g - grid[i, j, k + 1, c]
            step[q, c] = rate * acc
    flat = grid.reshape(nx * ny * nz, nc)  # a view of the (C-contiguous) grid
    for q in nb.prange(rows.shape[0]):
        for c in range(nc):
            flat[rows[q], c] -= step[q, c]
