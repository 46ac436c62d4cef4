"""Front-to-back alpha compositing of 2D splats: tile binning, the pure-PyTorch reference, the shared rules.

The compositing rules are those of 3DGS and gsplat, and every backend follows them exactly:
- splats are sorted by camera depth within each tile;
- ``alpha = min(0.99, opacity * exp(power))`` with ``power = -(a dx^2 + c dy^2)/2 - b dx dy`` and
  ``(dx, dy) = mean2d - pixel``; a splat with ``power > 0`` or ``alpha < 1/255`` is skipped;
- a pixel stops at the first splat that would bring its transmittance below ``1e-4`` (that splat is not drawn).

Outputs: ``rgb = sum w_i c_i``, ``depth = sum w_i z_i`` (accumulated, NOT divided by alpha) and
``alpha = 1 - prod (1 - alpha_i)`` with ``w_i = alpha_i T_i``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import torch

Tensor = torch.Tensor

ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4


@dataclass
class TileBins:
    """Splat-to-tile assignment.

    Attributes:
        tile_size: tile side in pixels.
        tiles_x, tiles_y: tile grid.
        ranges: (tiles_y * tiles_x + 1,) int64 offsets: tile t owns entries ``ranges[t]:ranges[t+1]``.
        ids: (E,) int64 splat indices, ordered by tile then front to back.
    """

    tile_size: int
    tiles_x: int
    tiles_y: int
    ranges: np.ndarray
    ids: np.ndarray


def bin_splats(means2d: np.ndarray, radii: np.ndarray, depths: np.ndarray, width: int, height: int,
               tile_size: int = 16) -> TileBins:
    """Assign each splat to every tile its 3-sigma square touches, each tile's list sorted by depth.

    Args: ``means2d`` (M, 2), ``radii`` (M,), ``depths`` (M,) as numpy; the image size in pixels. Depths are
    ordered at float32 precision (a tenth of a millimetre at a metre), ties by splat index.
    """
    tiles_x = (width + tile_size - 1) // tile_size
    tiles_y = (height + tile_size - 1) // tile_size
    order = depth_order(np.ascontiguousarray(depths, dtype=np.float32))
    ranges, ids = _bin_kernel(np.ascontiguousarray(means2d, dtype=np.float64),
                              np.ascontiguousarray(radii, dtype=np.float64), order, tile_size, tiles_x, tiles_y)
    return TileBins(tile_size, tiles_x, tiles_y, ranges, ids)


@numba.njit(cache=True, nogil=True)
def depth_order(depths: np.ndarray) -> np.ndarray:
    """``np.argsort(depths, kind="stable")`` of float32 ``depths`` (no NaN), as an LSD radix sort: three passes of
    11 bits over the order-preserving integer image of the floats (tools/bench_stages.py times it beside numpy's)."""
    n = depths.shape[0]
    keys = depths.view(np.uint32).copy()
    for i in range(n):  # negative floats reversed below the positive ones: unsigned order is float order
        if keys[i] == np.uint32(0x80000000):
            keys[i] = 0  # -0.0 ties with 0.0
        keys[i] = ~keys[i] if keys[i] >> 31 else keys[i] | np.uint32(0x80000000)
    idx = np.arange(n)
    tmp = np.empty(n, np.int64)
    count = np.empty(2048, np.int64)
    for shift in (0, 11, 22):
        count[:] = 0
        for i in range(n):
            count[(keys[idx[i]] >> shift) & 2047] += 1
        total = 0
        for b in range(2048):
            c = count[b]
            count[b] = total
            total += c
        for i in range(n):
            j = idx[i]
            b = (keys[j] >> shift) & 2047
            tmp[count[b]] = j
            count[b] += 1
        idx, tmp = tmp, idx
    return idx


@numba.njit(cache=True, nogil=True)
def _tile_rect(mx, my, r, tile_size, tiles_x, tiles_y):
    x0 = min(max(int(math.floor((mx - r) / tile_size)), 0), tiles_x - 1)
    x1 = min(max(int(math.floor((mx + r) / tile_size)), 0), tiles_x - 1)
    y0 = min(max(int(math.floor((my - r) / tile_size)), 0), tiles_y - 1)
    y1 = min(max(int(math.floor((my + r) / tile_size)), 0), tiles_y - 1)
    return x0, x1, y0, y1


@numba.njit(cache=True, nogil=True)
def _bin_kernel(means2d, radii, order, tile_size, tiles_x, tiles_y):
    # Counting sort by tile over splats visited front to back: each tile's list comes out depth-sorted.
    # The counts need no order: the first pass runs over the splats as stored and keeps each one's tile rectangle.
    n_tiles = tiles_x * tiles_y
    counts = np.zeros(n_tiles, np.int64)
    rects = np.empty((means2d.shape[0], 4), np.int32)
    for g in range(means2d.shape[0]):
        x0, x1, y0, y1 = _tile_rect(means2d[g, 0], means2d[g, 1], radii[g], tile_size, tiles_x, tiles_y)
        rects[g, 0], rects[g, 1], rects[g, 2], rects[g, 3] = x0, x1, y0, y1
        for ty in range(y0, y1 + 1):
            for tx in range(x0, x1 + 1):
                counts[ty * tiles_x + tx] += 1
    ranges = np.zeros(n_tiles + 1, np.int64)
    for t in range(n_tiles):
        ranges[t + 1] = ranges[t] + counts[t]
    cursor = ranges[:-1].copy()
    ids = np.empty(ranges[n_tiles], np.int64)
    for g in order:
        for ty in range(rects[g, 2], rects[g, 3] + 1):
            for tx in range(rects[g, 0], rects[g, 1] + 1):
                t = ty * tiles_x + tx
                ids[cursor[t]] = g
                cursor[t] += 1
    return ranges, ids


def composite_torch(means2d: Tensor, conics: Tensor, opacities: Tensor, colors: Tensor, depths: Tensor,
                    bins: TileBins, width: int, height: int) -> tuple[Tensor, Tensor, Tensor]:
    """Reference compositor in plain PyTorch: one dense (pixels x splats) block per tile, autograd backward.

    Slow and memory-hungry, but obviously right: the oracle the compiled backends are tested against.
    Returns rgb (H, W, 3), depth (H, W), alpha (H, W).
    """
    dtype, dev = means2d.dtype, means2d.device
    ts = bins.tile_size
    rgb = torch.zeros(height, width, 3, dtype=dtype, device=dev)
    depth = torch.zeros(height, width, dtype=dtype, device=dev)
    alpha_out = torch.zeros(height, width, dtype=dtype, device=dev)
    ids_all = torch.from_numpy(bins.ids).to(dev)
    rgb_tiles, depth_tiles, alpha_tiles, where = [], [], [], []
    for t in range(bins.tiles_x * bins.tiles_y):
        s, e = int(bins.ranges[t]), int(bins.ranges[t + 1])
        if s == e:
            continue
        ty, tx = divmod(t, bins.tiles_x)
        ys = torch.arange(ty * ts, min(height, (ty + 1) * ts), device=dev)
        xs = torch.arange(tx * ts, min(width, (tx + 1) * ts), device=dev)
        py, px = torch.meshgrid(ys, xs, indexing="ij")
        pix = torch.stack([px.reshape(-1), py.reshape(-1)], dim=-1).to(dtype)  # (P, 2) as (u, v)
        ids = ids_all[s:e]
        d = means2d[ids][None, :, :] - pix[:, None, :]  # (P, K, 2)
        con = conics[ids]
        power = -0.5 * (con[:, 0] * d[..., 0] ** 2 + con[:, 2] * d[..., 1] ** 2) - con[:, 1] * d[..., 0] * d[..., 1]
        alpha = torch.clamp(opacities[ids] * torch.exp(power), max=ALPHA_MAX)
        alpha = torch.where((power <= 0) & (alpha >= ALPHA_MIN), alpha, torch.zeros_like(alpha))
        t_incl = torch.cumprod(1 - alpha, dim=1)  # transmittance after each splat
        t_excl = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], dim=1)
        drawn = (t_incl >= T_MIN).to(dtype)  # a prefix of each row: transmittance only falls
        w = alpha * t_excl * drawn
        rgb_tiles.append(w @ colors[ids])
        depth_tiles.append(w @ depths[ids])
        alpha_tiles.append(1 - torch.prod(1 - alpha * drawn, dim=1))
        where.append((py.reshape(-1), px.reshape(-1)))
    if where:
        py = torch.cat([w_[0] for w_ in where])
        px = torch.cat([w_[1] for w_ in where])
        rgb = rgb.index_put((py, px), torch.cat(rgb_tiles))
        depth = depth.index_put((py, px), torch.cat(depth_tiles))
        alpha_out = alpha_out.index_put((py, px), torch.cat(alpha_tiles))
    return rgb, depth, alpha_out
