"""Numba kernels for the sparse (adaptive) grid: the same maths as :mod:`voxfuse.rendering.kernels`
on a grid stored as ``links`` + rows.

Layout (:class:`voxfuse.fields.sparse_field.SparseVoxelField`): ``links`` is an int32 ``[X, Y, Z]``
array over the vertices of the fine lattice holding the row of each vertex in ``data`` (``[N + 1,
C]`` float), where row ``N`` (the last) is the *empty row*: every unallocated vertex links to it,
it holds the empty value (density far below zero, features 0) and it never receives a gradient.
Pointing unallocated vertices at one row instead of -1 keeps the lookups branch-free: a corner
value is always ``data[links[i, j, k], c]``.

The dense kernels stay as they are (the default dense grid pays no indirection); each kernel here
is tested against its dense counterpart on the densified grid (tests/test_sparse_grid.py).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .kernels import _after_empty_block, _cell_weights, _corner, _ray_corner, _ray_setup, _softplus

_JIT = dict(cache=True, nogil=True)


@nb.njit(inline="always")
def _lerp8(data, c, r000, r001, r010, r011, r100, r101, r110, r111,
           w000, w001, w010, w011, w100, w101, w110, w111):
    return (w000 * data[r000, c] + w001 * data[r001, c] + w010 * data[r010, c] + w011 * data[r011, c]
            + w100 * data[r100, c] + w101 * data[r101, c] + w110 * data[r110, c] + w111 * data[r111, c])


@nb.njit(parallel=True, **_JIT)
def trilinear_forward(links, data, coords, out):
    """``out[n, c] = sum_corners w data[links[corner], c]`` for the first ``out.shape[1]`` channels
    (the dense :func:`~voxfuse.rendering.kernels.trilinear_forward` on rows)."""
    nx, ny, nz = links.shape
    nc = out.shape[1]
    for n in nb.prange(coords.shape[0]):
        i, j, k, w000, w001, w010, w011, w100, w101, w110, w111 = _cell_weights(coords, n, nx, ny, nz)
        r000, r001, r010, r011 = links[i, j, k], links[i, j, k + 1], links[i, j + 1, k], links[i, j + 1, k + 1]
        r100, r101, r110, r111 = links[i + 1, j, k], links[i + 1, j, k + 1], links[i + 1, j + 1, k], links[i + 1, j + 1, k + 1]
        for c in range(nc):
            out[n, c] = _lerp8(data, c, r000, r001, r010, r011, r100, r101, r110, r111,
                               w000, w001, w010, w011, w100, w101, w110, w111)


@nb.njit(parallel=True, fastmath=True, **_JIT)
def trilinear_linear_relu(links, data, coords, weight_t, bias, row_term, rows, out, first3):
    """The sparse :func:`~voxfuse.rendering.kernels.trilinear_linear_relu`: ``f = trilinear`` (all C
    channels), ``first3[n] = f[:3]``, ``out[n] = relu(weight_t^T f + bias + row_term[rows[n]])``."""
    nx, ny, nz = links.shape
    nc = data.shape[1]
    width = out.shape[1]
    n_samples = coords.shape[0]
    for b in nb.prange((n_samples + 255) // 256):
        acc = np.empty(width, np.float32)
        for n in range(b * 256, min(n_samples, (b + 1) * 256)):
            i, j, k, w000, w001, w010, w011, w100, w101, w110, w111 = _cell_weights(coords, n, nx, ny, nz)
            r000, r001, r010, r011 = links[i, j, k], links[i, j, k + 1], links[i, j + 1, k], links[i, j + 1, k + 1]
            r100, r101, r110, r111 = links[i + 1, j, k], links[i + 1, j, k + 1], links[i + 1, j + 1, k], links[i + 1, j + 1, k + 1]
            row = rows[n]
            for q in range(width):
                acc[q] = bias[q] + row_term[row, q]
            for c in range(nc):
                f = np.float32(_lerp8(data, c, r000, r001, r010, r011, r100, r101, r110, r111,
                                      w000, w001, w010, w011, w100, w101, w110, w111))
                if c < 3:
                    first3[n, c] = f
                for q in range(width):
                    acc[q] += f * weight_t[c, q]
            for q in range(width):
                out[n, q] = max(acc[q], np.float32(0.0))


@nb.njit(**_JIT)
def trilinear_backward(grad_out, coords, links, grad_data, touched):
    """Scatter ``grad_out`` into the rows of ``grad_data`` with the forward weights (serial: no write
    races) and set ``touched[row] = 1``; the empty row (the last) receives nothing."""
    nx, ny, nz = links.shape
    empty = grad_data.shape[0] - 1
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
                    r = links[i + di, j + dj, k + dk]
                    if r == empty:
                        continue
                    w = wx * wy * (fz if dk else gz)
                    touched[r] = 1
                    for c in range(nc):
                        grad_data[r, c] += w * grad_out[n, c]


@nb.njit(parallel=True, **_JIT)
def trilinear_backward_coords(links, data, coords, grad_out, grad_coords):
    """The sparse :func:`~voxfuse.rendering.kernels.trilinear_backward_coords` (gradient of
    ``sum_c grad_out[n, c] out[n, c]`` with respect to the vertex coordinates)."""
    nx, ny, nz = links.shape
    nc = grad_out.shape[1]
    for n in nb.prange(coords.shape[0]):
        i, fx = _corner(coords[n, 0], nx)
        j, fy = _corner(coords[n, 1], ny)
        k, fz = _corner(coords[n, 2], nz)
        gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
        r000, r001, r010, r011 = links[i, j, k], links[i, j, k + 1], links[i, j + 1, k], links[i, j + 1, k + 1]
        r100, r101, r110, r111 = links[i + 1, j, k], links[i + 1, j, k + 1], links[i + 1, j + 1, k], links[i + 1, j + 1, k + 1]
        sx, sy, sz = 0.0, 0.0, 0.0
        for c in range(nc):
            go = grad_out[n, c]
            v000, v001, v010, v011 = data[r000, c], data[r001, c], data[r010, c], data[r011, c]
            v100, v101, v110, v111 = data[r100, c], data[r101, c], data[r110, c], data[r111, c]
            sx += go * (gy * gz * (v100 - v000) + gy * fz * (v101 - v001) + fy * gz * (v110 - v010) + fy * fz * (v111 - v011))
            sy += go * (gx * gz * (v010 - v000) + gx * fz * (v011 - v001) + fx * gz * (v110 - v100) + fx * fz * (v111 - v101))
            sz += go * (gx * gy * (v001 - v000) + gx * fy * (v011 - v010) + fx * gy * (v101 - v100) + fx * fy * (v111 - v110))
        u = coords[n]
        grad_coords[n, 0] = sx if 0.0 <= u[0] <= nx - 1 else 0.0
        grad_coords[n, 1] = sy if 0.0 <= u[1] <= ny - 1 else 0.0
        grad_coords[n, 2] = sz if 0.0 <= u[2] <= nz - 1 else 0.0


@nb.njit(inline="always")
def _density_at(links, raw, u, v, w, shift, inv_unit):
    """``softplus(trilinear(raw[links], (u, v, w)) + shift) / unit`` (``raw`` ``[N + 1]``)."""
    nx, ny, nz = links.shape
    i, fx = _corner(u, nx)
    j, fy = _corner(v, ny)
    k, fz = _corner(w, nz)
    gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
    val = (
        gx * (gy * (gz * raw[links[i, j, k]] + fz * raw[links[i, j, k + 1]])
              + fy * (gz * raw[links[i, j + 1, k]] + fz * raw[links[i, j + 1, k + 1]]))
        + fx * (gy * (gz * raw[links[i + 1, j, k]] + fz * raw[links[i + 1, j, k + 1]])
                + fy * (gz * raw[links[i + 1, j + 1, k]] + fz * raw[links[i + 1, j + 1, k + 1]]))
    )
    return _softplus(val + shift) * inv_unit


@nb.njit(inline="always")
def _march_visible_one(r, origins, dirs, offsets, lo, hi, occ, blocks, bshift, cell, step, near, far,
                       links, raw, glo, gvox, shift, unit, threshold, out_t, out_alpha):
    """:func:`voxfuse.rendering.kernels._march_visible_one` with the density read through ``links``
    (the same lattice, skipping, thresholds and stopping rule)."""
    ox, oy, oz, ix, iy, iz, t0, t1 = _ray_setup(origins, dirs, r, lo, hi, near, far)
    if t1 <= t0:
        return 0
    dx, dy, dz = np.float64(dirs[r, 0]), np.float64(dirs[r, 1]), np.float64(dirs[r, 2])
    gx, gy, gz = occ.shape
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
                sigma = _density_at(links, raw, a2x + t * b2x, a2y + t * b2y, a2z + t * b2z, shift, inv_unit)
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
                  links, raw, glo, gvox, shift, unit, threshold, buffer_t, buffer_alpha, counts):
    """The sparse :func:`voxfuse.rendering.kernels.march_visible` (``raw`` ``[N + 1]`` rows)."""
    for r in nb.prange(origins.shape[0]):
        counts[r] = _march_visible_one(r, origins, dirs, offsets, lo, hi, occ, blocks, bshift, cell, step, near, far,
                                       links, raw, glo, gvox, shift, unit, threshold, buffer_t, buffer_alpha)


@nb.njit(parallel=True, **_JIT)
def deferred_sums(buffer_t, buffer_alpha, counts, origins, dirs, links, data, glo, gvox, out_feat, out_opacity, out_depth):
    """The sparse :func:`voxfuse.rendering.kernels.deferred_sums` (features read as
    ``data[links[vertex]]``, ``data`` ``[N + 1, C]`` rows)."""
    nx, ny, nz = links.shape
    nc = data.shape[1]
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
                l000, l001, l010, l011 = links[i, j, k], links[i, j, k + 1], links[i, j + 1, k], links[i, j + 1, k + 1]
                l100, l101, l110, l111 = links[i + 1, j, k], links[i + 1, j, k + 1], links[i + 1, j + 1, k], links[i + 1, j + 1, k + 1]
                for c in range(nc):
                    acc[c] += (w000 * data[l000, c] + w001 * data[l001, c] + w010 * data[l010, c] + w011 * data[l011, c]
                               + w100 * data[l100, c] + w101 * data[l101, c] + w110 * data[l110, c] + w111 * data[l111, c])
            scale = np.float32(1.0) / total if total > 0.0 else np.float32(0.0)
            for c in range(nc):
                out_feat[r, c] = acc[c] * scale
            out_opacity[r] = total
            out_depth[r] = depth


@nb.njit(parallel=True, **_JIT)
def occupancy(links, hot, out):
    """``out[i, j, k] = any(hot[links[corner]])`` over the 8 corners of cell ``(i, j, k)``
    (``out`` ``[X - 1, Y - 1, Z - 1]`` bool, ``hot`` ``[N + 1]`` bool per row)."""
    cx, cy, cz = out.shape
    for i in nb.prange(cx):
        for j in range(cy):
            for k in range(cz):
                out[i, j, k] = (hot[links[i, j, k]] or hot[links[i, j, k + 1]] or hot[links[i, j + 1, k]]
                                or hot[links[i, j + 1, k + 1]] or hot[links[i + 1, j, k]] or hot[links[i + 1, j, k + 1]]
                                or hot[links[i + 1, j + 1, k]] or hot[links[i + 1, j + 1, k + 1]])


@nb.njit(**_JIT)
def occupancy_from_rows(vertex_of_row, hot, out):
    """:func:`occupancy` in O(rows) instead of O(cells): ``out`` (``[X - 1, Y - 1, Z - 1]`` bool)
    is cleared, then the (up to) 8 cells around each hot allocated vertex are marked. ``hot[N]``
    (the empty row) hot marks every cell, as :func:`occupancy` would (a threshold of 0)."""
    cx, cy, cz = out.shape
    n = vertex_of_row.shape[0]
    flag = hot[n]
    out[:] = flag
    if flag:
        return
    for r in range(n):
        if not hot[r]:
            continue
        i, j, k = vertex_of_row[r, 0], vertex_of_row[r, 1], vertex_of_row[r, 2]
        for ii in range(max(i - 1, 0), min(i, cx - 1) + 1):
            for jj in range(max(j - 1, 0), min(j, cy - 1) + 1):
                for kk in range(max(k - 1, 0), min(k, cz - 1) + 1):
                    out[ii, jj, kk] = True


@nb.njit(parallel=True, **_JIT)
def smoothness_step_rows(links, vertex_of_row, data, rows, rate, step):
    """The sparse :func:`voxfuse.rendering.kernels.smoothness_step_rows`: at each listed row ``r``
    (vertex ``vertex_of_row[r]``, int32 ``[N, 3]``), ``data[r] -= rate * sum_{n in N6(v)} (data[r] -
    data[n])`` over the *allocated* 6-neighbours (the TV of the allocated sub-lattice: edges to the
    empty row are left out, as those to outside the grid are), every step computed before any row
    moves (``step`` ``[len(rows), C]`` scratch)."""
    nx, ny, nz = links.shape
    nc = data.shape[1]
    empty = data.shape[0] - 1
    for q in nb.prange(rows.shape[0]):
        r = rows[q]
        i, j, k = vertex_of_row[r, 0], vertex_of_row[r, 1], vertex_of_row[r, 2]
        for c in range(nc):
            step[q, c] = 0.0
        for a in range(6):
            ii, jj, kk = i, j, k
            if a == 0:
                ii = i - 1
            elif a == 1:
                ii = i + 1
            elif a == 2:
                jj = j - 1
            elif a == 3:
                jj = j + 1
            elif a == 4:
                kk = k - 1
            else:
                kk = k + 1
            if ii < 0 or ii >= nx or jj < 0 or jj >= ny or kk < 0 or kk >= nz:
                continue
            n = links[ii, jj, kk]
            if n == empty:
                continue
            for c in range(nc):
                step[q, c] += rate * (data[r, c] - data[n, c])
    for q in nb.prange(rows.shape[0]):
        r = rows[q]
        for c in range(nc):
            data[r, c] -= step[q, c]
