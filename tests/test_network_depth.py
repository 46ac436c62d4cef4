"""Monocular depth from a network (DESIGN section 4, ``network:NAME``), on a tiny model the test builds itself."""

from __future__ import annotations

import json

import numpy as np
import pytest

transformers = pytest.importorskip("transformers", reason="the [depth] extra (transformers) is not installed")


@pytest.fixture(scope="module")
def tiny_depth_model(tmp_path_factory):
    """A randomly initialised Depth Anything of 0.1 M parameters, saved as a model folder (built, not downloaded)."""
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    torch.manual_seed(0)
    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                            image_size=56, patch_size=14, out_features=["stage1", "stage2", "stage3", "stage4"],
                            reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32],
                              fusion_hidden_size=16, head_hidden_size=8, patch_size=14)
    model = DepthAnythingForDepthEstimation(cfg)
    with torch.no_grad():  # a head bias so the random model predicts a spread of disparities, not all zeros
        model.head.conv3.bias.fill_(5.0)
    out = tmp_path_factory.mktemp("tiny_depth_anything")
    model.save_pretrained(out)
    return out


def test_network_depth_loads_a_local_model_and_inverts_disparity(tiny_depth_model):
    from rrto_slam.depth.network import NetworkDepth

    net = NetworkDepth(str(tiny_depth_model), input_size=56)
    rgb = np.random.default_rng(0).random((48, 64, 3)).astype(np.float32)
    disp = net.disparity(rgb)
    depth = net(rgb)
    assert depth.shape == (48, 64) and depth.dtype == np.float32 and (depth > 0).all()
    np.testing.assert_allclose(depth, 1.0 / np.maximum(0.0305 * disp + 0.15, 1e-8), rtol=1e-5)


def test_missing_network_weights_are_one_clear_error(tmp_path):
    from rrto_slam.depth.network import NetworkDepth
    from rrto_slam.errors import InputError

    with pytest.raises(InputError, match="not in the local Hugging Face cache .nothing is downloaded"):
        NetworkDepth(str(tmp_path / "no-such-model"))


def test_track_with_network_depth(tiny_depth_model, tmp_path):
    from rrto_slam.cli import main
    from rrto_slam.synthetic import write_sequence

    seq = tmp_path / "seq"
    write_sequence(seq, frames=4, width=64, height=48, seed=2, motion="smooth")
    run = tmp_path / "run"
    assert main(["track", str(seq / "video.mp4"), "--out", str(run), "--no-progress", "--variant", "photometric",
                 "--depth", f"network:{tiny_depth_model}", "--set", "network.input_size=56"]) == 0
    doc = json.loads((run / "run.json").read_text())
    assert doc["status"] == "complete" and doc["depth"] == f"network:{tiny_depth_model}"
    assert doc["frames_tracked"] == 4 and doc["gaussians"] > 0
