"""Compiled per-splat kernels of the tracker (Numba).

The depth term evaluates every splat centre at the linearisation point and at the twelve central-difference
poses of each iteration; in PyTorch those 13 x N look-ups cost a third of a linearisation (9 ms for 19,200
splats), here a fraction of a millisecond.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from rrto_slam import restore_torch_threads


@numba.njit(parallel=True, cache=True, nogil=True)
def depth_residual_kernel(means, poses, depth, valid, fx, fy, cx, cy, out_res, out_ok):
    """For each pose b (B, 4, 4) and splat centre i (N, 3): camera z minus the bilinear look-up of ``depth``
    (H, W) where the centre projects, as ``grid_sample(align_corners=True, padding_mode='zeros')`` samples it.

    A look-up is valid (``out_ok``) when the centre is in front of the camera (z > 1e-3), projects inside the
    pixel-centre rectangle [0, W-1] x [0, H-1], and the bilinear look-up of ``valid`` (1 where depth was
    measured) exceeds 0.999; invalid residuals are 0.
    """
    n_pose = poses.shape[0]
    height, width = depth.shape
    for i in numba.prange(means.shape[0]):
        mx, my, mz = means[i, 0], means[i, 1], means[i, 2]
        for b in range(n_pose):
            x = poses[b, 0, 0] * mx + poses[b, 0, 1] * my + poses[b, 0, 2] * mz + poses[b, 0, 3]
            y = poses[b, 1, 0] * mx + poses[b, 1, 1] * my + poses[b, 1, 2] * mz + poses[b, 1, 3]
            z = poses[b, 2, 0] * mx + poses[b, 2, 1] * my + poses[b, 2, 2] * mz + poses[b, 2, 3]
            zs = z if z > 1e-3 else 1.0
            u = fx * x / zs + cx
            v = fy * y / zs + cy
            ok = z > 1e-3 and u >= 0.0 and u <= width - 1 and v >= 0.0 and v <= height - 1
            d = 0.0
            if ok:
                x0 = int(math.floor(u))
                y0 = int(math.floor(v))
                wx = u - x0
                wy = v - y0
                val = 0.0
                for oy in range(2):
                    yi = y0 + oy
                    if yi >= height:
                        continue
                    wgt_y = wy if oy == 1 else 1.0 - wy
                    for ox in range(2):
                        xi = x0 + ox
                        if xi >= width:
                            continue
                        wgt = wgt_y * (wx if ox == 1 else 1.0 - wx)
                        d += wgt * depth[yi, xi]
                        val += wgt * valid[yi, xi]
                ok = val > 0.999
            out_res[b, i] = z - d if ok else 0.0
            out_ok[b, i] = ok


def depth_residuals(means: np.ndarray, poses: np.ndarray, depth: np.ndarray, valid: np.ndarray, camera):
    """Residuals (B, N) and validity (B, N) of :func:`depth_residual_kernel`; float64 inputs."""
    out_res = np.empty((poses.shape[0], means.shape[0]))
    out_ok = np.empty((poses.shape[0], means.shape[0]), np.bool_)
    depth_residual_kernel(means, poses, depth, valid, float(camera.fx), float(camera.fy), float(camera.cx),
                          float(camera.cy), out_res, out_ok)
    restore_torch_threads()
    return out_res, out_ok


@numba.njit(parallel=True, cache=True, nogil=True)
def turned_fit_kernel(image, homographies, target, factor, min_alpha, out):
    """For each homography b (B, 3, 3), mapping a pixel of the turned view to the rendered view, the colour fit of
    ``image`` (H, W, 4: rgb and alpha) resampled through it against ``target`` (H // factor, W // factor, 3):
    bilinear samples as ``grid_sample(align_corners=True, padding_mode='zeros')`` takes them (zero where the ray
    points behind the camera), both pooled by ``factor`` as ``avg_pool2d``, the mean absolute colour error over the
    pooled pixels whose every pixel is covered (alpha > ``min_alpha``); inf where none is."""
    height, width = image.shape[0], image.shape[1]
    ph, pw = target.shape[0], target.shape[1]
    inv_area = 1.0 / (factor * factor)
    for b in numba.prange(homographies.shape[0]):
        hm = homographies[b]
        err = 0.0
        n = 0
        for qy in range(ph):
            for qx in range(pw):
                acc0 = acc1 = acc2 = 0.0
                n_cov = 0
                for sy in range(qy * factor, qy * factor + factor):
                    for sx in range(qx * factor, qx * factor + factor):
                        z = hm[2, 0] * sx + hm[2, 1] * sy + hm[2, 2]
                        s0 = s1 = s2 = s3 = 0.0
                        if z > 1e-6:
                            u = (hm[0, 0] * sx + hm[0, 1] * sy + hm[0, 2]) / z
                            v = (hm[1, 0] * sx + hm[1, 1] * sy + hm[1, 2]) / z
                            if -1.0 < u < width and -1.0 < v < height:
                                x0 = int(math.floor(u))
                                y0 = int(math.floor(v))
                                fx = u - x0
                                fy = v - y0
                                for dy in range(2):
                                    yy = y0 + dy
                                    if yy < 0 or yy >= height:
                                        continue
                                    wy = fy if dy else 1.0 - fy
                                    for dx in range(2):
                                        xx = x0 + dx
                                        if xx < 0 or xx >= width:
                                            continue
                                        wgt = wy * (fx if dx else 1.0 - fx)
                                        s0 += wgt * image[yy, xx, 0]
                                        s1 += wgt * image[yy, xx, 1]
                                        s2 += wgt * image[yy, xx, 2]
                                        s3 += wgt * image[yy, xx, 3]
                        acc0 += s0
                        acc1 += s1
                        acc2 += s2
                        if s3 > min_alpha:
                            n_cov += 1
                if n_cov * inv_area > 0.999:
                    err += (abs(acc0 * inv_area - target[qy, qx, 0]) + abs(acc1 * inv_area - target[qy, qx, 1])
                            + abs(acc2 * inv_area - target[qy, qx, 2])) / 3.0
                    n += 1
        out[b] = err / n if n > 0 else np.inf


def turned_fits_compiled(image: np.ndarray, homographies: np.ndarray, target: np.ndarray, factor: int,
                         min_alpha: float) -> np.ndarray:
    out = np.empty(homographies.shape[0])
    turned_fit_kernel(image, homographies, target, factor, min_alpha, out)
    restore_torch_threads()
    return out


@numba.njit(cache=True, inline="always")
def _huber(r, k, cutoff):
    """Truncated Huber cost and IRLS weight of one residual, as ``pose._huber_cost`` / ``pose._huber_weights``."""
    a = abs(r)
    c = min(a, cutoff)
    cost = 0.5 * c * c if c <= k else k * (c - 0.5 * k)
    if a <= k:
        return cost, 1.0
    if a <= cutoff:
        return cost, k / max(a, 1e-12)
    return cost, 0.0


@numba.njit(cache=True, nogil=True)
def normal_equations_kernel(rgb, target, covered, jac, factor, k_photo, cut_photo, depth_rows, depth_ok, steps,
                            depth_scale, k_depth, cut_depth, grad, hess):
    """One pass over a level's residuals: the robust cost (summed, unnormalised), and with ``jac`` (H, W, 3, 6, or
    empty for a cost alone) ``J^T W r`` into ``grad`` (6,) and ``J^T W J`` into ``hess`` (6, 6), as
    ``AlignmentLevel.linearize`` / ``cost`` build them with PyTorch (which is the reference). Serial, so its sums
    come out the same on every run.

    Colour: the render ``rgb`` (H, W, 3) and ``jac`` pooled by ``factor`` over the pooled pixels ``covered``
    (h, w) against ``target`` (h, w, 3). Depth (``depth_rows`` (R, N), R = 13 with a Jacobian, else 1): per splat
    with ``depth_ok``, the residual in row 0 and its Jacobian by central differences from rows 1-6 and 7-12
    (``steps``), the cost and weights scaled by ``depth_scale``.
    """
    with_jac = jac.shape[0] > 0
    h, w = covered.shape
    inv_area = 1.0 / (factor * factor)
    cost = 0.0
    j = np.empty(6)
    for qy in range(h):
        for qx in range(w):
            if not covered[qy, qx]:
                continue
            for c in range(3):
                s = 0.0
                for y in range(qy * factor, qy * factor + factor):
                    for x in range(qx * factor, qx * factor + factor):
                        s += rgb[y, x, c]
                r = s * inv_area - target[qy, qx, c]
                cst, wt = _huber(r, k_photo, cut_photo)
                cost += cst
                if not with_jac:
                    continue
                for d in range(6):
                    s = 0.0
                    for y in range(qy * factor, qy * factor + factor):
                        for x in range(qx * factor, qx * factor + factor):
                            s += jac[y, x, c, d]
                    j[d] = s * inv_area
                for a in range(6):
                    wa = wt * j[a]
                    grad[a] += wa * r
                    for b in range(a, 6):
                        hess[a, b] += wa * j[b]
    depth_cost = 0.0
    for i in range(depth_rows.shape[1]):
        if not depth_ok[i]:
            continue
        r = depth_rows[0, i]
        cst, wt = _huber(r, k_depth, cut_depth)
        depth_cost += cst
        if not with_jac:
            continue
        wt *= depth_scale
        for d in range(6):
            j[d] = (depth_rows[1 + d, i] - depth_rows[7 + d, i]) / (2.0 * steps[d])
        for a in range(6):
            wa = wt * j[a]
            grad[a] += wa * r
            for b in range(a, 6):
                hess[a, b] += wa * j[b]
    for a in range(6):
        for b in range(a):
            hess[a, b] = hess[b, a]
    return cost + depth_scale * depth_cost
