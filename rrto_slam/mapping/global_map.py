"""The global Gaussian model (docs/design.md section 1, step 5): growth at committed poses and replay training.

Poses are frozen here: the map only learns Gaussians. Densification follows 3DGS's rule in a small strategy
object: Gaussians whose mean screen-space gradient is large are cloned (small ones) or split (large ones),
faint ones are pruned.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from rrto_slam.camera import Intrinsics
from rrto_slam.config import MappingConfig
from rrto_slam.devices import HOST, to_host
from rrto_slam.geometry import invert, rotmat_to_quat
from rrto_slam.losses import photometric_loss
from rrto_slam.optim.adam import MapAdam
from rrto_slam.render import GaussianCloud, render
from rrto_slam.render.gaussians import lift_rgbd
from rrto_slam.render.projection import quat_wxyz_to_rotmat
from rrto_slam.stopping import stop_point

Tensor = torch.Tensor

_PARAMS = ("means", "quats", "log_scales", "opacity_logits", "colors", "sh_rest")


@dataclass
class DensifyStrategy:
    """3DGS-style clone / split / prune driven by accumulated screen-space gradients."""

    grad_threshold: float
    prune_opacity: float
    max_gaussians: int
    split_scale: float  # a Gaussian larger than this (world units) is split rather than cloned
    # the screen-space gradient's units: 1 per pixel (the tracking map), or (W / 2, H / 2) for 3DGS's NDC units
    grad_scale: tuple[float, float] = (1.0, 1.0)
    grad_sum: Tensor = field(default_factory=lambda: torch.zeros(0, device=HOST))
    count: Tensor = field(default_factory=lambda: torch.zeros(0, device=HOST))

    def reset(self, n: int, device: torch.device = HOST) -> None:
        self.grad_sum = torch.zeros(n, device=device)
        self.count = torch.zeros(n, device=device)

    def accumulate(self, index: Tensor, means2d_grad: Tensor | None) -> None:
        if means2d_grad is None:
            return
        g = means2d_grad * means2d_grad.new_tensor(self.grad_scale)
        self.grad_sum.index_add_(0, index, g.norm(dim=-1).to(self.grad_sum.dtype))
        self.count.index_add_(0, index, torch.ones(len(index), device=index.device))

    def step(self, cloud: GaussianCloud, gen: torch.Generator) -> tuple[Tensor, GaussianCloud]:
        """Returns ``keep`` (bool over the current Gaussians) and the new Gaussians to append."""
        with torch.no_grad():
            avg = self.grad_sum / self.count.clamp_min(1)
            big_grad = avg > self.grad_threshold
            room = max(self.max_gaussians - len(cloud), 0)
            if int(big_grad.sum()) > room:
                big_grad &= avg >= torch.topk(avg, room).values.min() if room > 0 else torch.zeros_like(big_grad)
            large = cloud.scales.max(-1).values > self.split_scale
            clone_idx = torch.nonzero(big_grad & ~large).squeeze(1)
            split_idx = torch.nonzero(big_grad & large).squeeze(1)
            clones = cloud.select(clone_idx).clone()
            # split: two samples from each large Gaussian, scales shrunk by 1.6 (3DGS)
            src = cloud.select(split_idx).clone()
            rot = quat_wxyz_to_rotmat(src.quats)
            halves = []
            for _ in range(2):
                # drawn on the host: the generator's stream, so the map, is the same on every device
                noise = torch.randn(len(src), 3, generator=gen, dtype=src.means.dtype, device=HOST).to(src.means)
                noise = noise * src.scales
                part = src.clone()
                part.means = src.means + (rot @ noise[..., None])[..., 0]
                part.log_scales = src.log_scales - np.log(1.6)
                halves.append(part)
            keep = torch.sigmoid(cloud.opacity_logits) >= self.prune_opacity
            keep[split_idx] = False
            new = GaussianCloud.cat([clones, *halves])
            sources = torch.cat([clone_idx, split_idx, split_idx])  # the Gaussian each new one came from
        return keep, new, sources


def to_world(cloud: GaussianCloud, camera_to_world: Tensor) -> GaussianCloud:
    """Gaussians given in a camera's coordinates, expressed in the world: means and orientations move."""
    c2w = camera_to_world.to(cloud.means)
    out = cloud.detach().clone()
    out.means = cloud.means.detach() @ c2w[:3, :3].T + c2w[:3, 3]
    q_pose = rotmat_to_quat(c2w[:3, :3].double())  # TUM order (x, y, z, w)
    out.quats = _quat_mul(torch.cat([q_pose[3:], q_pose[:3]]).to(out.quats.dtype), cloud.quats.detach())
    return out


def _quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a * b`` of (w, x, y, z) quaternions; ``a`` (4,), ``b`` (N, 4)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


class GlobalMap:
    """World-frame Gaussians grown from committed frames and trained by replaying them with frozen poses."""

    def __init__(self, camera: Intrinsics, cfg: MappingConfig, backend: str = "auto", seed: int = 0,
                 compiled: bool = True):
        self.camera, self.cfg, self.backend, self.compiled = camera, cfg, backend, compiled
        self.cloud: GaussianCloud | None = None
        self.born = torch.zeros(0, dtype=torch.long, device=HOST)  # per Gaussian: the frame that inserted it
        self.gen = torch.Generator(HOST).manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.opt: MapAdam | None = None
        self.extent = 1.0
        self.steps = 0
        self.strategy = DensifyStrategy(cfg.densify_grad, cfg.prune_opacity, cfg.max_gaussians, split_scale=0.0)

    def __len__(self) -> int:
        return 0 if self.cloud is None else len(self.cloud)

    # -- growth ------------------------------------------------------------------------------------------------
    def add_frame(self, frames: Sequence[tuple[Tensor, Tensor]], depth: Tensor | None,
                  local: GaussianCloud | None = None) -> int:
        """Commit the last of ``frames``: insert Gaussians for what the map does not explain, then replay-train.

        Args: ``frames``: ``(rgb (H, W, 3), world_to_camera (4, 4))`` of every committed frame, the new one last (the
        map keeps no poses of its own: the caller owns them). ``depth`` (H, W) metres with 0 = invalid (None: nothing
        is inserted). ``local``: the frame's fitted local model (one Gaussian per pixel, in camera coordinates); its
        Gaussians are inserted, moved to the world, instead of fresh unfitted lifts, so the map renders the new frame
        as sharply as the local model does from the start. Returns the number inserted.
        """
        rgb, world_to_camera = frames[-1]
        inserted = 0
        if depth is not None:
            inserted = self._insert(rgb, depth, world_to_camera.to(rgb), local, len(frames) - 1)
        if self.cloud is not None and self.cfg.replay_iters > 0:
            self.replay(self.cfg.replay_iters, frames)
        return inserted

    def _insert(self, rgb: Tensor, depth: Tensor, w2c: Tensor, local: GaussianCloud | None, frame: int,
                stride: int = 1) -> int:
        """Lift the pixels the map does not explain; with ``stride`` > 1 only every stride-th pixel of each row and
        column, each Gaussian ``stride`` times as wide (refinement's starting model at a fine resolution)."""
        valid = depth > 0
        if stride > 1:
            grid = torch.zeros_like(valid)
            grid[stride // 2::stride, stride // 2::stride] = True
            valid &= grid
        if self.cloud is None:
            new_mask = valid
            self.extent = float(depth[valid].median()) if valid.any() else 1.0
            self.strategy.split_scale = 0.01 * self.extent
        else:
            with torch.no_grad():
                out = render(self.cloud, self.camera, w2c, backend=self.backend, compiled=self.compiled)
            rendered = out.expected_depth()
            new_mask = valid & ((out.alpha < self.cfg.insert_alpha)
                                | (depth < rendered * (1 - self.cfg.insert_depth_ratio)))
        n = int(new_mask.sum())
        if n == 0:
            return 0
        if local is not None and len(local) == new_mask.numel():
            new = to_world(local.select(torch.nonzero(new_mask.reshape(-1)).squeeze(1)), invert(w2c))
        else:
            new = lift_rgbd(rgb, depth, self.camera, camera_to_world=invert(w2c), mask=new_mask, scale_factor=stride)
        self._append(new, torch.full((n,), frame, dtype=torch.long, device=new.means.device))
        return n

    def insert(self, rgb: Tensor, depth: Tensor, world_to_camera: Tensor, frame: int, stride: int = 1) -> int:
        """Add the Gaussians a frame's depth gives where the map does not explain it (the rule of
        :meth:`add_frame`), without training; returns how many."""
        return self._insert(rgb, depth, world_to_camera.to(rgb), None, frame, stride)

    def start_from(self, cloud: GaussianCloud, born: Tensor) -> None:
        """Replace the model by ``cloud`` (``born``: each Gaussian's frame), with a fresh optimiser."""
        self.cloud, self.opt, self.born = None, None, born[:0]
        self._append(cloud, born)

    def _append(self, new: GaussianCloud, born: Tensor, keep: Tensor | None = None) -> None:
        """Add Gaussians (``born``: the frame each came from) and optionally drop some, carrying Adam's moments for
        the ones that stay."""
        old = self.cloud
        self.born = torch.cat([self.born.to(born.device) if keep is None else self.born[keep], born])
        if old is None:
            self._set_cloud(new.detach(), {})
            return
        kept = old.detach() if keep is None else old.detach().select(keep)
        n_new = len(new)

        def carry(prev: Tensor) -> Tensor:
            prev = prev if keep is None else prev[keep]
            return torch.cat([prev, prev.new_zeros(n_new, *prev.shape[1:])])

        self._set_cloud(GaussianCloud.cat([kept, new.detach().to(kept.means.dtype)]), self._moments(old, carry))

    def set_sh_degree(self, degree: int) -> None:
        """Raise every Gaussian's spherical-harmonic degree (the new coefficients start at zero, so the image does
        not change until they learn); the other parameters keep their Adam moments."""
        old = self.cloud
        if degree <= old.sh_degree:
            return
        k = (degree + 1) ** 2 - 1

        def pad(t: Tensor) -> Tensor:
            out = t.new_zeros(len(t), k, 3)
            out[:, : t.shape[1]] = t
            return out

        moments = self._moments(old, lambda t: t)
        if "sh_rest" in moments:
            moments["sh_rest"] = {**moments["sh_rest"], "exp_avg": pad(moments["sh_rest"]["exp_avg"]),
                                  "exp_avg_sq": pad(moments["sh_rest"]["exp_avg_sq"])}
        rest = pad(old.sh_rest.detach()) if old.sh_rest is not None else old.means.new_zeros(len(old), k, 3)
        self._set_cloud(GaussianCloud(**{**old.detach().tensors(), "sh_rest": rest}), moments)

    def _moments(self, cloud: GaussianCloud, fn) -> dict[str, dict]:
        """Adam's state of each parameter of ``cloud`` with ``fn`` applied to its moments."""
        out = {}
        for name in self._params(cloud):
            st = self.opt.state.get(getattr(cloud, name), {}) if self.opt is not None else {}
            if st:
                out[name] = {"exp_avg": fn(st["exp_avg"]), "exp_avg_sq": fn(st["exp_avg_sq"]), "step": st["step"]}
        return out

    def _set_cloud(self, cloud: GaussianCloud, moments: dict[str, dict]) -> None:
        """Make ``cloud`` the trained model: a fresh Adam over its tensors with the current learning rates and the
        given moments (per parameter name)."""
        self.cloud = cloud.map(lambda t: t.clone().requires_grad_(True))
        lr = {"means": self.cfg.lr_means * self.extent, "quats": self.cfg.lr_quat, "log_scales": self.cfg.lr_scale,
              "opacity_logits": self.cfg.lr_opacity, "colors": self.cfg.lr_color,
              "sh_rest": self.cfg.lr_color / 20}  # 3DGS: the higher SH bands at a twentieth of the base colour's
        if self.opt is not None:  # a schedule may have moved the rates since (refinement's decaying means)
            lr.update({g["name"]: g["lr"] for g in self.opt.param_groups})
        self.opt = MapAdam([{"params": [getattr(self.cloud, k)], "lr": lr[k], "name": k}
                            for k in self._params(self.cloud)], eps=1e-15, compiled=self.compiled)
        for name, st in moments.items():
            self.opt.state[getattr(self.cloud, name)] = st
        self.strategy.reset(len(self.cloud), self.cloud.means.device)

    @staticmethod
    def _params(cloud: GaussianCloud) -> list[str]:
        return [k for k in _PARAMS if getattr(cloud, k) is not None]

    def render_depth(self, world_to_camera: Tensor) -> tuple[np.ndarray, np.ndarray]:
        """The model's expected depth and alpha (H, W) at a pose, as arrays."""
        with torch.no_grad():
            out = render(self.cloud, self.camera, world_to_camera, backend=self.backend, compiled=self.compiled)
        return to_host(out.expected_depth()), to_host(out.alpha)

    def depth_at(self, world_to_camera: Tensor) -> np.ndarray | None:
        """The model's depth (H, W) float32 at a pose where it covers the image (rendered alpha above
        ``insert_alpha``), 0 elsewhere; None before the model exists."""
        if self.cloud is None:
            return None
        rendered, alpha = self.render_depth(world_to_camera.float())
        return np.where(alpha > self.cfg.insert_alpha, rendered, 0).astype(np.float32)

    def geometry_before(self, frame: int) -> GaussianCloud:
        """The Gaussians inserted by committed frames up to and including ``frame`` (detached): what the window
        refinement aligns frames after ``frame`` to, so no frame is pulled towards its own insertion."""
        return self.cloud.detach().select(self.born <= frame)

    def move_frame(self, frame: int, old: Tensor, new: Tensor, scale: float = 1.0) -> None:
        """Frame ``frame``'s pose changed from world-to-camera ``old`` to ``new`` (window refinement, bundle
        adjustment): the Gaussians it inserted move with it, so they keep their place in that camera's view; with
        ``scale`` their distance from the camera (and their size) is also multiplied by it (the bundle adjustment's
        change of the frame's depth scale)."""
        sel = self.born == frame
        if not bool(sel.any()):
            return
        like = self.cloud.means  # the cloud's dtype and device
        with torch.no_grad():
            if scale == 1.0:
                moved = to_world(self.cloud.select(sel), (invert(new.double()) @ old.double()).to(like))
            else:
                in_camera = to_world(self.cloud.select(sel), old.double().to(like))
                in_camera.means = in_camera.means * scale
                moved = to_world(in_camera, invert(new.double()).to(like))
                self.cloud.log_scales[sel] = self.cloud.log_scales[sel] + math.log(scale)
            self.cloud.means[sel] = moved.means
            self.cloud.quats[sel] = moved.quats

    # -- training -------------------------------------------------------------------------------------------------
    def _sample_frame(self, n: int) -> int:
        """CF-3DGS's replay: ``recent_fraction`` of draws from the newer half of ``n`` frames, the rest older."""
        if n == 1:
            return 0
        half = n // 2
        if half == 0 or self.rng.random() < self.cfg.recent_fraction:
            return int(self.rng.integers(half, n))
        return int(self.rng.integers(0, half))

    def replay(self, iters: int, frames: Sequence[tuple[Tensor, Tensor]]) -> float:
        """``iters`` Adam steps on the Gaussians over frames sampled from ``frames`` (``(rgb, world_to_camera)`` of
        every committed frame; poses frozen). Returns the last loss."""
        loss_value = float("nan")
        for _ in range(iters):
            stop_point()
            rgb, w2c = frames[self._sample_frame(len(frames))]
            loss_value, _ = self.train_step(rgb, w2c)
            if self.cfg.densify_every > 0 and self.steps % self.cfg.densify_every == 0:
                self.densify()
        return loss_value

    def train_step(self, rgb: Tensor, world_to_camera: Tensor, extra=None) -> tuple[float, Tensor]:
        """One Adam step on the Gaussians towards ``rgb`` seen from ``world_to_camera`` (L1 + SSIM), accumulating
        the densification statistics. ``extra``: another optimiser stepped with it (refinement's poses, whose
        gradient reaches ``world_to_camera``). Returns the loss and the render (detached)."""
        self.opt.zero_grad(set_to_none=True)
        if extra is not None:
            extra.zero_grad(set_to_none=True)
        out = render(self.cloud, self.camera, world_to_camera, backend=self.backend, compiled=self.compiled)
        if out.splats is not None:
            out.splats.means2d.retain_grad()
        loss = photometric_loss(out.rgb, rgb, self.cfg.lambda_ssim, compiled=self.compiled)
        loss.backward()
        self.opt.step()
        if extra is not None:
            extra.step()
        if out.splats is not None:
            self.strategy.accumulate(out.splats.index, out.splats.means2d.grad)
        self.steps += 1
        return float(loss.detach()), out.rgb.detach()

    def densify(self) -> None:
        """Clone / split the Gaussians whose screen-space gradient was large since the last call, prune faint ones."""
        keep, new, sources = self.strategy.step(self.cloud.detach(), self.gen)
        self._append(new, self.born[sources], keep)

    def reset_opacity(self, ceiling: float = 0.01) -> None:
        """3DGS's opacity reset: every opacity capped at ``ceiling``, its Adam moments cleared."""
        with torch.no_grad():
            cap = math.log(ceiling / (1 - ceiling))
            self.cloud.opacity_logits.clamp_(max=cap)
        st = self.opt.state.get(self.cloud.opacity_logits)
        if st:
            st["exp_avg"].zero_()
            st["exp_avg_sq"].zero_()
