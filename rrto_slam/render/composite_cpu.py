"""Compiled multi-threaded CPU compositor (Numba) with a hand-written backward pass.

Same rules as :mod:`rrto_slam.render.composite`. Forward runs front to back per pixel with early termination
and stores the final transmittance and the last drawn entry; backward walks the same splats back to front,
recovering each transmittance by division (as the 3DGS CUDA kernels do) instead of storing per-splat state.
Tiles run in parallel; gradients are written per (tile, splat) entry, so no two threads touch one value, and
summed per splat afterwards, which keeps the result deterministic. Arithmetic inside the kernels is float64.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from rrto_slam.render.composite import ALPHA_MAX, ALPHA_MIN, T_MIN, TileBins

Tensor = torch.Tensor

# Per-entry packed splat record: the kernels read one contiguous row per splat.
_MX, _MY, _CA, _CB, _CC, _OP, _R, _G, _B, _Z, _PMIN = range(11)
_N_GRAD = 10  # gradient columns: every record field but _PMIN
# Below power = log(ALPHA_MIN / opacity) a splat is too faint to draw; the kernels skip exp() there. The margin
# keeps that shortcut strictly conservative, so the exact alpha test still makes every decision.
_PMIN_MARGIN = 1e-6


@numba.njit(parallel=True, cache=True, fastmath=False, nogil=True)
def _forward_kernel(rec, ranges, width, height, tile_size, tiles_x, out_rgb, out_depth, out_t, out_last):
    n_tiles = ranges.shape[0] - 1
    for t in numba.prange(n_tiles):
        s = ranges[t]
        e = ranges[t + 1]
        ty = t // tiles_x
        tx = t - ty * tiles_x
        for py in range(ty * tile_size, min(height, (ty + 1) * tile_size)):
            for px in range(tx * tile_size, min(width, (tx + 1) * tile_size)):
                trans = 1.0
                cr = 0.0
                cg = 0.0
                cb = 0.0
                cz = 0.0
                last = -1
                for k in range(s, e):
                    dx = rec[k, _MX] - px
                    dy = rec[k, _MY] - py
                    power = -0.5 * (rec[k, _CA] * dx * dx + rec[k, _CC] * dy * dy) - rec[k, _CB] * dx * dy
                    if power > 0.0 or power < rec[k, _PMIN]:
                        continue
                    alpha = min(ALPHA_MAX, rec[k, _OP] * math.exp(power))
                    if alpha < ALPHA_MIN:
                        continue
                    t_next = trans * (1.0 - alpha)
                    if t_next < T_MIN:
                        break
                    w = alpha * trans
                    cr += w * rec[k, _R]
                    cg += w * rec[k, _G]
                    cb += w * rec[k, _B]
                    cz += w * rec[k, _Z]
                    trans = t_next
                    last = k
                out_rgb[py, px, 0] = cr
                out_rgb[py, px, 1] = cg
                out_rgb[py, px, 2] = cb
                out_depth[py, px] = cz
                out_t[py, px] = trans
                out_last[py, px] = last


@numba.njit(parallel=True, cache=True, fastmath=False, nogil=True)
def _backward_kernel(rec, ranges, width, height, tile_size, tiles_x, out_t, out_last,
                     g_rgb, g_depth, g_alpha, grad):
    """grad (E, _N_GRAD) receives dL/d(rec) per entry: mean2d (2), conic (3), opacity, rgb (3), depth."""
    n_tiles = ranges.shape[0] - 1
    for t in numba.prange(n_tiles):
        s = ranges[t]
        ty = t // tiles_x
        tx = t - ty * tiles_x
        for py in range(ty * tile_size, min(height, (ty + 1) * tile_size)):
            for px in range(tx * tile_size, min(width, (tx + 1) * tile_size)):
                last = out_last[py, px]
                if last < 0:
                    continue
                t_final = out_t[py, px]
                gr = g_rgb[py, px, 0]
                gg = g_rgb[py, px, 1]
                gb = g_rgb[py, px, 2]
                gz = g_depth[py, px]
                ga = g_alpha[py, px]
                trans = t_final
                # colour / depth of everything behind the current splat, composited from full transmittance
                br = 0.0
                bg = 0.0
                bb = 0.0
                bz = 0.0
                for k in range(last, s - 1, -1):
                    dx = rec[k, _MX] - px
                    dy = rec[k, _MY] - py
                    power = -0.5 * (rec[k, _CA] * dx * dx + rec[k, _CC] * dy * dy) - rec[k, _CB] * dx * dy
                    if power > 0.0 or power < rec[k, _PMIN]:
                        continue
                    gauss = math.exp(power)
                    raw = rec[k, _OP] * gauss
                    alpha = min(ALPHA_MAX, raw)
                    if alpha < ALPHA_MIN:
                        continue
                    one_m = 1.0 - alpha
                    trans = trans / one_m  # transmittance in front of this splat
                    w = alpha * trans
                    grad[k, _R] += w * gr
                    grad[k, _G] += w * gg
                    grad[k, _B] += w * gb
                    grad[k, _Z] += w * gz
                    d_alpha = trans * (gr * (rec[k, _R] - br) + gg * (rec[k, _G] - bg) + gb * (rec[k, _B] - bb)
                                       + gz * (rec[k, _Z] - bz)) + ga * t_final / one_m
                    br = alpha * rec[k, _R] + one_m * br
                    bg = alpha * rec[k, _G] + one_m * bg
                    bb = alpha * rec[k, _B] + one_m * bb
                    bz = alpha * rec[k, _Z] + one_m * bz
                    if raw > ALPHA_MAX:
                        continue  # clamped: no gradient to opacity or shape
                    grad[k, _OP] += d_alpha * gauss
                    d_power = d_alpha * raw
                    grad[k, _MX] += -d_power * (rec[k, _CA] * dx + rec[k, _CB] * dy)
                    grad[k, _MY] += -d_power * (rec[k, _CB] * dx + rec[k, _CC] * dy)
                    grad[k, _CA] += -0.5 * d_power * dx * dx
                    grad[k, _CB] += -d_power * dx * dy
                    grad[k, _CC] += -0.5 * d_power * dy * dy


def _pack(means2d: Tensor, conics: Tensor, opacities: Tensor, colors: Tensor, depths: Tensor,
          ids: np.ndarray) -> np.ndarray:
    per_splat = torch.cat([means2d, conics, opacities[:, None], colors, depths[:, None]], dim=1).detach()
    return _gather_records(np.ascontiguousarray(per_splat.to(torch.float64).cpu().numpy()), ids)


@numba.njit(cache=True, nogil=True)
def _gather_records(per_splat, ids):
    rec = np.empty((ids.shape[0], _PMIN + 1))
    for k in range(ids.shape[0]):
        for j in range(_PMIN):
            rec[k, j] = per_splat[ids[k], j]
        op = rec[k, _OP]
        rec[k, _PMIN] = math.log(ALPHA_MIN / op) - _PMIN_MARGIN if op > 0 else -np.inf
    return rec


class _CompositeCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, depths, bins: TileBins, width: int, height: int):
        rec = _pack(means2d, conics, opacities, colors, depths, bins.ids)
        rgb = np.empty((height, width, 3), np.float64)
        depth = np.empty((height, width), np.float64)
        trans = np.empty((height, width), np.float64)
        last = np.empty((height, width), np.int64)
        _forward_kernel(rec, bins.ranges, width, height, bins.tile_size, bins.tiles_x, rgb, depth, trans, last)
        ctx.bins, ctx.size, ctx.n = bins, (width, height), means2d.shape[0]
        ctx.rec, ctx.trans, ctx.last = rec, trans, last
        dtype, dev = means2d.dtype, means2d.device
        as_t = lambda a: torch.from_numpy(a).to(dtype=dtype, device=dev)  # noqa: E731
        return as_t(rgb), as_t(depth), as_t(1.0 - trans)

    @staticmethod
    def backward(ctx, g_rgb, g_depth, g_alpha):
        width, height = ctx.size
        bins = ctx.bins
        as_np = lambda g: np.ascontiguousarray(g.detach().to(torch.float64).cpu().numpy())  # noqa: E731
        grad = np.zeros((len(bins.ids), _N_GRAD), np.float64)
        _backward_kernel(ctx.rec, bins.ranges, width, height, bins.tile_size, bins.tiles_x, ctx.trans, ctx.last,
                         as_np(g_rgb), as_np(g_depth), as_np(g_alpha), grad)
        dtype, dev = g_rgb.dtype, g_rgb.device
        per_splat = torch.zeros(ctx.n, _N_GRAD, dtype=torch.float64)
        per_splat.index_add_(0, torch.from_numpy(bins.ids), torch.from_numpy(grad))
        per_splat = per_splat.to(dtype=dtype, device=dev)
        return (per_splat[:, 0:2], per_splat[:, 2:5], per_splat[:, 5], per_splat[:, 6:9], per_splat[:, 9],
                None, None, None)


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
    img = np.zeros((2, 2, 3))
    d = np.zeros((2, 2))
    tr = np.zeros((2, 2))
    last = np.zeros((2, 2), np.int64)
    _forward_kernel(rec, ranges, 2, 2, 16, 1, img, d, tr, last)
    _backward_kernel(rec, ranges, 2, 2, 16, 1, tr, last, img, d, d, np.zeros((1, _N_GRAD)))
    return time.perf_counter() - t0
