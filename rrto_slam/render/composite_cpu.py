"""Compiled multi-threaded CPU compositor (Numba) with a hand-written backward pass.

Same rules as :mod:`rrto_slam.render.composite`. Forward runs front to back with per-pixel early termination
and stores the final transmittance and the last drawn entry; backward walks the same splats back to front,
recovering each transmittance by division (as the 3DGS CUDA kernels do) instead of storing per-splat state.
Inside a tile the loops are splat-major: each splat touches only the pixels of its exact footprint.
Tiles run in parallel; gradients are written per (tile, splat) entry, so no two threads touch one value, and
summed per splat afterwards, which keeps the result deterministic. Arithmetic inside the kernels is float64, compiled
with the fast-math flags that let LLVM reassociate and vectorise (``_FASTMATH``: not the ones that assume no NaN or
infinity, which the kernels test for): the forward-mode pass is a fifth faster, results agree to 1e-13.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from rrto_slam import restore_torch_threads
from rrto_slam.render.composite import ALPHA_MAX, ALPHA_MIN, T_MIN, TileBins

Tensor = torch.Tensor

# Packed splat record, one contiguous row per splat; a tile's entries index the rows.
_MX, _MY, _CA, _CB, _CC, _OP, _R, _G, _B, _Z, _PMIN = range(11)
_N_GRAD = 10  # gradient columns: every record field but _PMIN
# Below power = log(ALPHA_MIN / opacity) a splat is too faint to draw; the kernels skip exp() there. The margin
# keeps that shortcut strictly conservative, so the exact alpha test still makes every decision.
_PMIN_MARGIN = 1e-6
_NO_TANGENTS = np.zeros((0, 0))
_FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}
_NO_JAC = np.zeros((0, 0, 3, 0))


@numba.njit(cache=True, inline="always")
def _footprint(rec, k, x0, x1, y0, y1):
    """Pixel box (inclusive) of entry k inside the tile [x0, x1) x [y0, y1): where power >= _PMIN can hold.

    power >= pmin is the ellipse d^T conic d <= -2 pmin, whose bounding box has half-widths
    sqrt(-2 pmin * cov_xx) and sqrt(-2 pmin * cov_yy); cov = conic^-1. Outside it alpha < ALPHA_MIN.
    """
    a = rec[k, _CA]
    b = rec[k, _CB]
    c = rec[k, _CC]
    det = a * c - b * b
    e2 = -2.0 * rec[k, _PMIN]
    if det <= 0.0 or e2 <= 0.0:
        return 0, -1, 0, -1
    rx = math.sqrt(e2 * c / det) + 1e-6
    ry = math.sqrt(e2 * a / det) + 1e-6
    mx = rec[k, _MX]
    my = rec[k, _MY]
    bx0 = max(x0, int(math.ceil(mx - rx)))
    bx1 = min(x1 - 1, int(math.floor(mx + rx)))
    by0 = max(y0, int(math.ceil(my - ry)))
    by1 = min(y1 - 1, int(math.floor(my + ry)))
    return bx0, bx1, by0, by1


@numba.njit(cache=True, inline="always")
def _tile_bounds(t, tiles_x, tile_size, width, height):
    """Pixel range [x0, x1) x [y0, y1) of tile t."""
    ty = t // tiles_x
    x0 = (t - ty * tiles_x) * tile_size
    y0 = ty * tile_size
    return x0, min(width, x0 + tile_size), y0, min(height, y0 + tile_size)


@numba.njit(cache=True, inline="always")
def _alpha_at(mx, ca, cb, cc, op, pmin, px, dy):
    """Alpha of a splat (centre x ``mx``, conic ``ca, cb, cc``, opacity ``op``, power floor ``pmin``: its record's
    fields, read once per splat by the caller) at pixel column px (dy = mean_y - row), by the shared rules; -1
    where it is skipped.

    Returns (alpha, raw = opacity * gauss, gauss, dx).
    """
    dx = mx - px
    power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
    if power > 0.0 or power < pmin:
        return -1.0, 0.0, 0.0, dx
    gauss = math.exp(power)
    raw = op * gauss
    alpha = min(ALPHA_MAX, raw)
    if alpha < ALPHA_MIN:
        return -1.0, raw, gauss, dx
    return alpha, raw, gauss, dx


@numba.njit(parallel=True, cache=True, fastmath=_FASTMATH, nogil=True)
def _forward_kernel(rec, tan, ids, ranges, width, height, tile_size, tiles_x, out_rgb, out_depth, out_t, out_last,
                    out_jac):
    """Front-to-back compositing. Splat-major inside a tile: each splat visits only the pixels of its footprint,
    each pixel keeps its own transmittance and stops (``done``) at the first splat that would push it below T_MIN.

    ``rec`` holds one record per splat and ``ids`` the splat of each (tile, splat) entry. With ``tan`` (M, 2 n)
    holding d mean2d x / d xi_j then d mean2d y / d xi_j per splat for n directions, it also carries d rgb / d xi_j
    forward (forward-mode, into ``out_jac`` (H, W, 3, n)); n = 0 is the plain forward pass. ``out_last`` holds
    entries.
    """
    n_dir = tan.shape[1] // 2
    n_tiles = ranges.shape[0] - 1
    for t in numba.prange(n_tiles):
        x0, x1, y0, y1 = _tile_bounds(t, tiles_x, tile_size, width, height)
        w = x1 - x0
        n_pix = w * (y1 - y0)
        trans = np.ones(n_pix)
        acc = np.zeros((n_pix, 4))
        last = np.full(n_pix, -1, np.int64)
        done = np.zeros(n_pix, np.bool_)
        d_trans = np.zeros((n_pix, n_dir))
        d_acc = np.zeros((n_pix, 3, n_dir))
        active = n_pix
        for k in range(ranges[t], ranges[t + 1]):
            if active == 0:
                break
            s = ids[k]
            bx0, bx1, by0, by1 = _footprint(rec, s, x0, x1, y0, y1)
            mx, my, ca, cb, cc = rec[s, _MX], rec[s, _MY], rec[s, _CA], rec[s, _CB], rec[s, _CC]
            op, pmin, cr, cg, cbl, cz = rec[s, _OP], rec[s, _PMIN], rec[s, _R], rec[s, _G], rec[s, _B], rec[s, _Z]
            for py in range(by0, by1 + 1):
                dy = my - py
                for px in range(bx0, bx1 + 1):
                    p = (py - y0) * w + (px - x0)
                    if done[p]:
                        continue
                    alpha, raw, _, dx = _alpha_at(mx, ca, cb, cc, op, pmin, px, dy)
                    if alpha < 0.0:
                        continue
                    tp = trans[p]
                    t_next = tp * (1.0 - alpha)
                    if t_next < T_MIN:
                        done[p] = True
                        active -= 1
                        continue
                    wt = alpha * tp
                    if n_dir > 0:
                        gx = -(ca * dx + cb * dy)  # d power / d mean2d
                        gy = -(cb * dx + cc * dy)
                        for j in range(n_dir):
                            d_alpha = raw * (gx * tan[s, j] + gy * tan[s, n_dir + j]) if raw <= ALPHA_MAX else 0.0
                            d_w = d_alpha * tp + alpha * d_trans[p, j]
                            d_acc[p, 0, j] += d_w * cr
                            d_acc[p, 1, j] += d_w * cg
                            d_acc[p, 2, j] += d_w * cbl
                            d_trans[p, j] = d_trans[p, j] * (1.0 - alpha) - tp * d_alpha
                    acc[p, 0] += wt * cr
                    acc[p, 1] += wt * cg
                    acc[p, 2] += wt * cbl
                    acc[p, 3] += wt * cz
                    trans[p] = t_next
                    last[p] = k
        for py in range(y0, y1):
            for px in range(x0, x1):
                p = (py - y0) * w + (px - x0)
                for c in range(3):
                    out_rgb[py, px, c] = acc[p, c]
                    for j in range(n_dir):
                        out_jac[py, px, c, j] = d_acc[p, c, j]
                out_depth[py, px] = acc[p, 3]
                out_t[py, px] = trans[p]
                out_last[py, px] = last[p]


@numba.njit(parallel=True, cache=True, fastmath=_FASTMATH, nogil=True)
def _backward_kernel(rec, ids, ranges, width, height, tile_size, tiles_x, out_t, out_last,
                     g_rgb, g_depth, g_alpha, grad):
    """grad (E, _N_GRAD) receives dL/d(rec) per entry: mean2d (2), conic (3), opacity, rgb (3), depth (``rec`` per
    splat, ``ids`` the splat of each entry, as in the forward kernel).

    Walks each tile's splats back to front from the last drawn one; per pixel it keeps the transmittance
    (recovered by division) and the colour/depth of everything behind the current splat.
    """
    n_tiles = ranges.shape[0] - 1
    for t in numba.prange(n_tiles):
        x0, x1, y0, y1 = _tile_bounds(t, tiles_x, tile_size, width, height)
        w = x1 - x0
        n_pix = w * (y1 - y0)
        trans = np.empty(n_pix)
        behind = np.zeros((n_pix, 4))
        last = np.empty(n_pix, np.int64)
        g_pix = np.empty((n_pix, 5))
        k_max = -1
        for py in range(y0, y1):
            for px in range(x0, x1):
                p = (py - y0) * w + (px - x0)
                trans[p] = out_t[py, px]
                last[p] = out_last[py, px]
                k_max = max(k_max, last[p])
                g_pix[p, 0] = g_rgb[py, px, 0]
                g_pix[p, 1] = g_rgb[py, px, 1]
                g_pix[p, 2] = g_rgb[py, px, 2]
                g_pix[p, 3] = g_depth[py, px]
                g_pix[p, 4] = g_alpha[py, px] * out_t[py, px]  # dL/dA * T_final, reused per splat
        for k in range(k_max, ranges[t] - 1, -1):
            s = ids[k]
            bx0, bx1, by0, by1 = _footprint(rec, s, x0, x1, y0, y1)
            mx, my, ca, cb, cc = rec[s, _MX], rec[s, _MY], rec[s, _CA], rec[s, _CB], rec[s, _CC]
            op, pmin, cr, cg, cbl, cz = rec[s, _OP], rec[s, _PMIN], rec[s, _R], rec[s, _G], rec[s, _B], rec[s, _Z]
            g_mx = 0.0
            g_my = 0.0
            g_ca = 0.0
            g_cb = 0.0
            g_cc = 0.0
            g_op = 0.0
            g_r = 0.0
            g_g = 0.0
            g_b = 0.0
            g_z = 0.0
            for py in range(by0, by1 + 1):
                dy = my - py
                for px in range(bx0, bx1 + 1):
                    p = (py - y0) * w + (px - x0)
                    if k > last[p]:
                        continue
                    alpha, raw, gauss, dx = _alpha_at(mx, ca, cb, cc, op, pmin, px, dy)
                    if alpha < 0.0:
                        continue
                    one_m = 1.0 - alpha
                    tp = trans[p] / one_m  # transmittance in front of this splat
                    trans[p] = tp
                    wt = alpha * tp
                    g0, g1, g2, g3 = g_pix[p, 0], g_pix[p, 1], g_pix[p, 2], g_pix[p, 3]
                    g_r += wt * g0
                    g_g += wt * g1
                    g_b += wt * g2
                    g_z += wt * g3
                    b0, b1, b2, b3 = behind[p, 0], behind[p, 1], behind[p, 2], behind[p, 3]
                    d_alpha = tp * (g0 * (cr - b0) + g1 * (cg - b1) + g2 * (cbl - b2) + g3 * (cz - b3)) \
                        + g_pix[p, 4] / one_m
                    behind[p, 0] = alpha * cr + one_m * b0
                    behind[p, 1] = alpha * cg + one_m * b1
                    behind[p, 2] = alpha * cbl + one_m * b2
                    behind[p, 3] = alpha * cz + one_m * b3
                    if raw > ALPHA_MAX:
                        continue  # clamped: no gradient to opacity or shape
                    g_op += d_alpha * gauss
                    d_power = d_alpha * raw
                    g_mx -= d_power * (ca * dx + cb * dy)
                    g_my -= d_power * (cb * dx + cc * dy)
                    g_ca -= 0.5 * d_power * dx * dx
                    g_cb -= d_power * dx * dy
                    g_cc -= 0.5 * d_power * dy * dy
            grad[k, _MX] = g_mx
            grad[k, _MY] = g_my
            grad[k, _CA] = g_ca
            grad[k, _CB] = g_cb
            grad[k, _CC] = g_cc
            grad[k, _OP] = g_op
            grad[k, _R] = g_r
            grad[k, _G] = g_g
            grad[k, _B] = g_b
            grad[k, _Z] = g_z


def _pack(means2d: Tensor, conics: Tensor, opacities: Tensor, colors: Tensor, depths: Tensor) -> np.ndarray:
    return pack_records(_as_f64(means2d), _as_f64(conics), _as_f64(opacities), _as_f64(colors), _as_f64(depths))


def pack_records(means2d: np.ndarray, conics: np.ndarray, opacities: np.ndarray, colors: np.ndarray,
                 depths: np.ndarray) -> np.ndarray:
    """One contiguous float64 record per splat, the layout the kernels read (each tile's entries index it)."""
    rec = _gather_records(means2d, conics, opacities, colors, depths)
    restore_torch_threads()
    return rec


def _as_f64(t: Tensor) -> np.ndarray:
    """A float64 view where the tensor is one (strided views of the projection's rows included: the packing kernel
    reads them in place)."""
    return t.detach().to(torch.float64).cpu().numpy()


@numba.njit(parallel=True, cache=True, nogil=True)
def _gather_records(means2d, conics, opacities, colors, depths):
    rec = np.empty((means2d.shape[0], _PMIN + 1))
    for k in numba.prange(means2d.shape[0]):
        rec[k, _MX] = means2d[k, 0]
        rec[k, _MY] = means2d[k, 1]
        rec[k, _CA] = conics[k, 0]
        rec[k, _CB] = conics[k, 1]
        rec[k, _CC] = conics[k, 2]
        op = opacities[k]
        rec[k, _OP] = op
        rec[k, _R] = colors[k, 0]
        rec[k, _G] = colors[k, 1]
        rec[k, _B] = colors[k, 2]
        rec[k, _Z] = depths[k]
        rec[k, _PMIN] = math.log(ALPHA_MIN / op) - _PMIN_MARGIN if op > 0 else -np.inf
    return rec


def composite_arrays(rec: np.ndarray, bins: TileBins, width: int, height: int, tangents: np.ndarray | None = None):
    """The forward pass on packed records (:func:`pack_records`): rgb (H, W, 3), accumulated depth (H, W), final
    transmittance (H, W) and the last drawn entry per pixel (H, W), all numpy; the last two are what
    :func:`composite_backward_arrays` needs. With ``tangents`` (M, 12) per splat (d mean2d / d xi: the six x
    rows, then the six y rows), also the colour's Jacobian (H, W, 3, 6), returned fifth."""
    rgb = np.empty((height, width, 3), np.float64)
    depth = np.empty((height, width), np.float64)
    trans = np.empty((height, width), np.float64)
    last = np.empty((height, width), np.int64)
    jac = _NO_JAC if tangents is None else np.empty((height, width, 3, tangents.shape[1] // 2))
    _forward_kernel(rec, _NO_TANGENTS if tangents is None else tangents, bins.ids, bins.ranges, width, height,
                    bins.tile_size, bins.tiles_x, rgb, depth, trans, last, jac)
    restore_torch_threads()
    if tangents is None:
        return rgb, depth, trans, last
    return rgb, depth, trans, last, jac


def composite_backward_arrays(rec: np.ndarray, bins: TileBins, width: int, height: int, trans: np.ndarray,
                              last: np.ndarray, g_rgb: np.ndarray, g_depth: np.ndarray, g_alpha: np.ndarray,
                              n: int) -> np.ndarray:
    """dL / d(record fields) summed per splat, (n, 10): mean2d (2), conic (3), opacity, rgb (3), depth, from the
    loss's gradients w.r.t. the forward pass's rgb, depth and alpha (float64 numpy, contiguous)."""
    grad = np.zeros((len(bins.ids), _N_GRAD), np.float64)
    _backward_kernel(rec, bins.ids, bins.ranges, width, height, bins.tile_size, bins.tiles_x, trans, last, g_rgb,
                     g_depth, g_alpha, grad)
    restore_torch_threads()
    return _sum_per_splat(grad, bins.ids, n)


class _CompositeCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, depths, bins: TileBins, width: int, height: int):
        rec = _pack(means2d, conics, opacities, colors, depths)
        rgb, depth, trans, last = composite_arrays(rec, bins, width, height)
        ctx.bins, ctx.size, ctx.n = bins, (width, height), means2d.shape[0]
        ctx.rec, ctx.trans, ctx.last = rec, trans, last
        dtype, dev = means2d.dtype, means2d.device
        as_t = lambda a: torch.from_numpy(a).to(dtype=dtype, device=dev)  # noqa: E731
        return as_t(rgb), as_t(depth), as_t(1.0 - trans)

    @staticmethod
    def backward(ctx, g_rgb, g_depth, g_alpha):
        width, height = ctx.size
        as_np = lambda g: np.ascontiguousarray(g.detach().to(torch.float64).cpu().numpy())  # noqa: E731
        grad = composite_backward_arrays(ctx.rec, ctx.bins, width, height, ctx.trans, ctx.last, as_np(g_rgb),
                                         as_np(g_depth), as_np(g_alpha), ctx.n)
        per_splat = torch.from_numpy(grad).to(dtype=g_rgb.dtype, device=g_rgb.device)
        return (per_splat[:, 0:2], per_splat[:, 2:5], per_splat[:, 5], per_splat[:, 6:9], per_splat[:, 9],
                None, None, None)


@numba.njit(cache=True, nogil=True)
def _sum_per_splat(grad, ids, n):
    """Sum the (tile, splat) entries' gradients per splat, in entry order (deterministic)."""
    out = np.zeros((n, grad.shape[1]))
    for k in range(ids.shape[0]):
        g = ids[k]
        for j in range(grad.shape[1]):
            out[g, j] += grad[k, j]
    return out


def composite_cpu(means2d: Tensor, conics: Tensor, opacities: Tensor, colors: Tensor, depths: Tensor,
                  bins: TileBins, width: int, height: int) -> tuple[Tensor, Tensor, Tensor]:
    """Compiled compositor; same arguments and results as :func:`~rrto_slam.render.composite.composite_torch`."""
    return _CompositeCPU.apply(means2d, conics, opacities, colors, depths, bins, width, height)


def warm_up() -> float:
    """Compile (or load from Numba's cache) both kernels on a tiny input; returns the seconds it took."""
    import time

    t0 = time.perf_counter()
    rec = np.zeros((1, _PMIN + 1))
    rec[0, [_CA, _CC, _OP, _PMIN]] = (1.0, 1.0, 0.5, -5.0)
    ranges = np.array([0, 1], np.int64)
    ids = np.zeros(1, np.int64)
    img = np.zeros((2, 2, 3))
    d = np.zeros((2, 2))
    tr = np.zeros((2, 2))
    last = np.zeros((2, 2), np.int64)
    _forward_kernel(rec, _NO_TANGENTS, ids, ranges, 2, 2, 16, 1, img, d, tr, last, _NO_JAC)
    _backward_kernel(rec, ids, ranges, 2, 2, 16, 1, tr, last, img, d, d, np.zeros((1, _N_GRAD)))
    return time.perf_counter() - t0


def composite_cpu_pose_jvp(means2d: Tensor, conics: Tensor, opacities: Tensor, colors: Tensor,
                           depths: Tensor, tangents: Tensor, bins: TileBins, width: int, height: int):
    """Forward compositing plus the Jacobian of the colour w.r.t. 6 pose directions.

    ``tangents`` (M, 2, 6): d mean2d / d xi for each splat. Returns rgb (H, W, 3), depth (H, W, accumulated),
    alpha (H, W) and jac (H, W, 3, 6), all float64 tensors (no autograd).
    """
    rec = _pack(means2d, conics, opacities, colors, depths)
    tan = tangents.detach().to(torch.float64).reshape(-1, 12).cpu().numpy()  # (M, [dx_0..5, dy_0..5])
    rgb, depth, trans, _, jac = composite_arrays(rec, bins, width, height, np.ascontiguousarray(tan))
    return torch.from_numpy(rgb), torch.from_numpy(depth), torch.from_numpy(1.0 - trans), torch.from_numpy(jac)
