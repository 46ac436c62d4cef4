"""Monocular depth from a network (docs/design.md section 4, ``network:NAME``): optional extra ``rrto-slam[depth]``.

A depth-estimation model of Hugging Face ``transformers`` (for example ``depth-anything/Depth-Anything-V2-Small-hf``)
is loaded from the local model cache or from a folder, never downloaded: fetch it once yourself
(``huggingface-cli download NAME``). Images are resized so the short side is ``input_size`` (a multiple of the
14-pixel ViT patch) and normalised with the ImageNet statistics, as Depth Anything is trained.

Such models predict relative disparity. As CF-3DGS does for Depth Anything, depth is ``1 / (scale * disparity +
shift)`` with its constants (0.0305, 0.15), floored at 1e-8 before the inverse. That depth is consistent within a
frame but not across frames; the pipeline fixes the scale once (median depth 1 on the first frame) and brings each
later frame's prediction to the global model's scale (the median ratio to the rendered depth where the model
covers the frame).
"""

from __future__ import annotations

import numpy as np
import torch

from rrto_slam.errors import InputError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
PATCH = 14


class NetworkDepth:
    """``depth = NetworkDepth(name)(rgb)``: (H, W) float32 depth of an RGB image in [0, 1]."""

    def __init__(self, name: str, input_size: int = 518, scale: float = 0.0305, shift: float = 0.15,
                 device: str = "cpu"):
        try:
            from transformers import AutoModelForDepthEstimation
        except ImportError:
            raise InputError("--depth network:NAME needs the optional extra: pip install 'rrto-slam[depth]' "
                             "(Hugging Face transformers)") from None
        try:
            self.model = AutoModelForDepthEstimation.from_pretrained(name, local_files_only=True).eval().to(device)
        except (OSError, ValueError) as exc:
            raise InputError(f"depth network {name!r}: not a model folder and not in the local Hugging Face cache "
                             f"(nothing is downloaded; fetch it once with `huggingface-cli download {name}` or pass "
                             f"its folder): {str(exc).splitlines()[0]}") from None
        self.name, self.device = name, device
        self._args = (name, input_size, scale, shift, device)
        self.input_size = max(PATCH, int(round(input_size / PATCH)) * PATCH)
        self.scale, self.shift = scale, shift
        self._mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)

    def __getstate__(self) -> dict:  # a checkpoint stores where the weights are, not the weights
        return {"args": self._args}

    def __setstate__(self, state: dict) -> None:
        self.__init__(*state["args"])

    def _input(self, rgb: np.ndarray) -> torch.Tensor:
        h, w = rgb.shape[:2]
        s = self.input_size / min(h, w)
        size = (max(PATCH, int(round(h * s / PATCH)) * PATCH), max(PATCH, int(round(w * s / PATCH)) * PATCH))
        x = torch.from_numpy(np.ascontiguousarray(rgb, dtype=np.float32)).permute(2, 0, 1)[None]
        x = torch.nn.functional.interpolate(x, size=size, mode="bicubic", align_corners=False).clamp(0, 1)
        return ((x - self._mean) / self._std).to(self.device)

    @torch.no_grad()
    def disparity(self, rgb: np.ndarray) -> np.ndarray:
        """The network's relative disparity at the image's size, (H, W)."""
        pred = self.model(pixel_values=self._input(rgb)).predicted_depth
        pred = torch.nn.functional.interpolate(pred[:, None].float().cpu(), size=rgb.shape[:2], mode="bicubic",
                                               align_corners=False)
        return pred[0, 0].numpy()

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        d = self.scale * self.disparity(rgb) + self.shift
        return (1.0 / np.maximum(d, 1e-8)).astype(np.float32)


def to_model_scale(depth: np.ndarray, rendered: np.ndarray | None, alpha: np.ndarray | None,
                   coverage_alpha: float, min_overlap: int) -> tuple[np.ndarray, float | None]:
    """``depth`` times the median of rendered / predicted where the model covers the frame; unchanged (and None
    for the ratio) when it covers fewer than ``min_overlap`` pixels."""
    from rrto_slam.depth.geometric import median_ratio, model_coverage

    if rendered is None:
        return depth, None
    ratio = median_ratio(rendered, depth, model_coverage(rendered, alpha, coverage_alpha) & (depth > 0), min_overlap)
    if ratio is None:
        return depth, None
    return (depth * ratio).astype(np.float32), ratio
