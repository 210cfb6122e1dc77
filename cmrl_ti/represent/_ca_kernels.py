"""Taichi kernels of the collision-aware preprocessing, one per stage (see :mod:`.collision_aware`).

All kernels are parallel over (image, row) with the columns in an inner loop (a 3-D ``ndrange`` spends more on
index arithmetic than on these per-pixel bodies on CPU); buffers are torch tensors passed as
``ti.types.ndarray`` (zero-copy on the runtime's device). The camera model is the renderer's (``sim/render.py``):
pixel (i, j) looks along ``d = (1, (cx - (j + 0.5)) / f, (cy - (i + 0.5)) / f)`` in the camera frame (x forward,
y left, z up) and its value is the z-depth ``s`` of the surface point ``s * d``.

Taichi compiles with fast-math, which may assume that no value is NaN or infinite; validity of the raw input
is therefore decided on the float's bit pattern (positive floats order like their bits as integers), and every
float the kernels compare afterwards is finite.
"""

# No `from __future__ import annotations` here: Taichi reads kernel annotations as live objects.
import taichi as ti

MIN_FRONT_M = 1e-4
"""A sphere whose nearest point is closer to the image plane than this covers the whole image (its projected
bounding box is unbounded); every pixel is then tested."""
_INF_BITS = 0x7F800000  # +inf; positive NaNs lie above, negative values (and -0, negative NaNs) below 0


@ti.func
def _valid_clipped(x, max_bits, max_range):
    """(1 if 0 < x <= +inf else 0, x clipped to ``max_range``) decided on bits: NaN, 0, negatives are invalid."""
    bits = ti.bit_cast(x, ti.i32)
    ok = ti.cast((bits > 0) & (bits <= _INF_BITS), ti.i32)
    value = 0.0
    if ok:
        value = ti.select(bits >= max_bits, max_range, x)
    return ok, value


@ti.kernel
def prepare_kernel(
    depth: ti.types.ndarray(dtype=ti.f32, ndim=3),
    clipped: ti.types.ndarray(dtype=ti.f32, ndim=3),
    filled: ti.types.ndarray(dtype=ti.f32, ndim=3),
    image_u8: ti.types.ndarray(dtype=ti.u8, ndim=3),
    zbuf: ti.types.ndarray(dtype=ti.f32, ndim=3),
    snapped: ti.types.ndarray(dtype=ti.u8, ndim=3),
    max_range: ti.f32, max_bits: ti.i32, radius: ti.f32, empty: ti.f32,
):
    """Validity, clipping, far-filling of invalid pixels, the Canny input, and ``zbuf = I_corr``.

    ``clipped``: valid depth clipped to the range, 0 where invalid. ``filled``: as ``clipped`` but invalid pixels
    take the farthest valid depth of their 3 x 3 neighbourhood (``max_range`` when there is none). ``image_u8``:
    ``filled`` scaled to 0-255 over the range. ``zbuf``: ``clipped - radius`` where valid, ``empty`` elsewhere.
    ``snapped`` is cleared.
    """
    height, width = depth.shape[1], depth.shape[2]
    scale = 255.0 / max_range
    for n, i in ti.ndrange(depth.shape[0], height):
        for j in range(width):
            ok, t = _valid_clipped(depth[n, i, j], max_bits, max_range)
            fill = t
            if ok == 0:
                far = -1.0
                for a in range(ti.max(i - 1, 0), ti.min(i + 2, height)):
                    for b in range(ti.max(j - 1, 0), ti.min(j + 2, width)):
                        ok_nb, t_nb = _valid_clipped(depth[n, a, b], max_bits, max_range)
                        if ok_nb:
                            far = ti.max(far, t_nb)
                fill = ti.select(far > 0.0, far, max_range)
            clipped[n, i, j] = t
            filled[n, i, j] = fill
            image_u8[n, i, j] = ti.cast(ti.min(fill * scale + 0.5, 255.0), ti.u8)
            zbuf[n, i, j] = ti.select(ok == 1, t - radius, empty)
            snapped[n, i, j] = ti.cast(0, ti.u8)


@ti.kernel
def snap_kernel(
    canny: ti.types.ndarray(dtype=ti.u8, ndim=3),
    clipped: ti.types.ndarray(dtype=ti.f32, ndim=3),
    filled: ti.types.ndarray(dtype=ti.f32, ndim=3),
    discontinuity: ti.types.ndarray(dtype=ti.u8, ndim=3),
    snapped: ti.types.ndarray(dtype=ti.u8, ndim=3),
    jump_factor: ti.f32, snap_radius: ti.i32,
):
    """Keep Canny pixels at depth discontinuities and mark their nearest-depth valid pixel within the radius.

    A Canny pixel of depth ``t`` (``filled``) is a discontinuity when its 3 x 3 neighbourhood holds a depth above
    ``jump_factor * t`` or below ``t / jump_factor`` (``jump_factor = 1 + min_jump_ratio``). Its snapped pixel is,
    among the valid pixels of the ``(2 R + 1)`` square whose depth is within ``jump_factor`` of the square's
    minimum (the nearest surface), the one closest to it (first in row-major order on ties); none in reach: no
    point. Several edge pixels may mark one pixel: ``snapped`` is the deduplicated point set.
    """
    height, width = canny.shape[1], canny.shape[2]
    for n, i in ti.ndrange(canny.shape[0], height):
        for j in range(width):
            disc = 0
            if canny[n, i, j] != 0:
                t = filled[n, i, j]
                hi, lo = t, t
                for a in range(ti.max(i - 1, 0), ti.min(i + 2, height)):
                    for b in range(ti.max(j - 1, 0), ti.min(j + 2, width)):
                        hi = ti.max(hi, filled[n, a, b])
                        lo = ti.min(lo, filled[n, a, b])
                if hi > jump_factor * t or t > jump_factor * lo:
                    disc = 1
                    a0, a1 = ti.max(i - snap_radius, 0), ti.min(i + snap_radius + 1, height)
                    b0, b1 = ti.max(j - snap_radius, 0), ti.min(j + snap_radius + 1, width)
                    nearest = 3.0e38
                    for a in range(a0, a1):
                        for b in range(b0, b1):
                            c = clipped[n, a, b]
                            if c > 0.0:
                                nearest = ti.min(nearest, c)
                    # The closest pixel (in the image) on the nearest surface: no jump between it and the minimum.
                    bound = nearest * jump_factor
                    best, bi, bj = 1 << 30, -1, -1
                    for a in range(a0, a1):
                        for b in range(b0, b1):
                            c = clipped[n, a, b]
                            dist2 = (a - i) * (a - i) + (b - j) * (b - j)
                            if c > 0.0 and c <= bound and dist2 < best:
                                best, bi, bj = dist2, a, b
                    if bi >= 0:
                        snapped[n, bi, bj] = ti.cast(1, ti.u8)
            discontinuity[n, i, j] = ti.cast(disc, ti.u8)


@ti.func
def _pixel_range(lo_ratio, hi_ratio, centre, focal, size):
    """Pixels whose centre ray ``(centre - (k + 0.5)) / focal`` lies in ``[lo_ratio, hi_ratio]``, clamped."""
    first = ti.floor(centre - 0.5 - focal * hi_ratio)
    last = ti.ceil(centre - 0.5 - focal * lo_ratio)
    k0 = ti.cast(ti.min(ti.max(first, 0.0), size - 1.0), ti.i32)
    k1 = ti.cast(ti.min(ti.max(last, 0.0), size - 1.0), ti.i32)
    return k0, k1


@ti.kernel
def inflate_kernel(
    snapped: ti.types.ndarray(dtype=ti.u8, ndim=3),
    clipped: ti.types.ndarray(dtype=ti.f32, ndim=3),
    zbuf: ti.types.ndarray(dtype=ti.f32, ndim=3),
    focal: ti.f32, cx: ti.f32, cy: ti.f32, radius: ti.f32,
):
    """Back-project every snapped pixel and min-composite a sphere of ``radius`` around it into ``zbuf``.

    The sphere is rendered over its conservative projected bounding box (the whole image when it reaches the
    image plane): each pixel's ray takes the z-depth of its near intersection, lowered with ``atomic_min``; when
    the camera is inside the sphere every pixel reads 0.
    """
    height, width = zbuf.shape[1], zbuf.shape[2]
    inv_f = 1.0 / focal
    r2 = radius * radius
    for n, pi in ti.ndrange(snapped.shape[0], height):
        for pj in range(width):
            if snapped[n, pi, pj] != 0:
                x = clipped[n, pi, pj]
                y = x * (cx - (ti.cast(pj, ti.f32) + 0.5)) * inv_f
                z = x * (cy - (ti.cast(pi, ti.f32) + 0.5)) * inv_f
                i0, i1, j0, j1 = 0, height - 1, 0, width - 1
                near, far = x - radius, x + radius
                if near > MIN_FRONT_M:
                    # Extreme ratios y'/x', z'/x' over the sphere's bounding cube bound its projection.
                    u_hi = (y + radius) / ti.select(y + radius > 0.0, near, far)
                    u_lo = (y - radius) / ti.select(y - radius < 0.0, near, far)
                    v_hi = (z + radius) / ti.select(z + radius > 0.0, near, far)
                    v_lo = (z - radius) / ti.select(z - radius < 0.0, near, far)
                    j0, j1 = _pixel_range(u_lo, u_hi, cx, focal, ti.cast(width, ti.f32))
                    i0, i1 = _pixel_range(v_lo, v_hi, cy, focal, ti.cast(height, ti.f32))
                c2 = x * x + y * y + z * z - r2  # |C|^2 - r^2 <= 0: the camera is inside the sphere
                for i in range(i0, i1 + 1):
                    v = (cy - (ti.cast(i, ti.f32) + 0.5)) * inv_f
                    bz = z * v
                    vv = 1.0 + v * v
                    for j in range(j0, j1 + 1):
                        u = (cx - (ti.cast(j, ti.f32) + 0.5)) * inv_f
                        s = -1.0
                        if c2 <= 0.0:
                            s = 0.0
                        else:
                            b = x + y * u + bz  # d . C
                            if b > 0.0:
                                disc = b * b - (vv + u * u) * c2
                                if disc >= 0.0:
                                    s = c2 / (b + ti.sqrt(disc))  # near root, cancellation-free form
                        if s >= 0.0 and s < zbuf[n, i, j]:
                            ti.atomic_min(zbuf[n, i, j], s)


@ti.kernel
def finalize_kernel(
    zbuf: ti.types.ndarray(dtype=ti.f32, ndim=3),
    out: ti.types.ndarray(dtype=ti.f32, ndim=3),
    max_range: ti.f32, empty: ti.f32,
):
    """``I_ca = clip(zbuf, 0, max_range)``; pixels still at ``empty`` (invalid, uncovered) read 0."""
    for n, i in ti.ndrange(zbuf.shape[0], zbuf.shape[1]):
        for j in range(zbuf.shape[2]):
            z = zbuf[n, i, j]
            out[n, i, j] = ti.select(z >= 0.5 * empty, 0.0, ti.min(ti.max(z, 0.0), max_range))
