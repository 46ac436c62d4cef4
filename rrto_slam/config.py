"""Configuration: one dataclass tree, filled from YAML presets in ``configs/`` and ``--set key=value``.

A preset is data: it names values to change from the defaults below, and may ``base:`` another preset.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from rrto_slam.errors import InputError
from rrto_slam.variants import CONSISTENCY, DEFAULT_VARIANT, StagesConfig, variant_names, variant_path

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


@dataclass
class LocalModelConfig:
    """docs/design.md section 1, step 1: one Gaussian per pixel of the reference frame, fitted with positions frozen."""

    max_iters: int = 100  # the paper caps at 1000
    psnr_target: float = 40.0  # stop early above this (CF-3DGS: 35 dB); a sharper local model tracks better
    lr_color: float = 0.02
    lr_opacity: float = 0.05
    lr_scale: float = 0.01
    opacity: float = 0.9  # initial opacity of lifted Gaussians
    # initial scale as a fraction of the pixel footprint: at 1.0 a pixel blends splats from about two pixels
    # around, which biases rendered depth towards the nearest of them on slanted surfaces
    scale_factor: float = 0.5


@dataclass
class TrackingConfig:
    """docs/design.md section 1 step 2: relative pose of frame k against the frozen local model of frame k-1."""

    solver: str = "gn"  # "gn": coarse-to-fine Levenberg-Marquardt; "adam": the paper's protocol
    lambda_ssim: float = 0.2  # L_photo = (1 - lambda) L1 + lambda (1 - SSIM), for "adam"
    lambda_depth: float = 0.0  # weight of the depth term (L1 between rendered and sensor depth)
    lambda_depth_fine: float | None = None  # gn: full-resolution level's depth weight (None: lambda_depth)
    # adam
    iters: int = 300
    lr: float = 1e-3
    # gn
    pyramid: list[int] = field(default_factory=lambda: [4, 2, 1])  # downsampling factor of each level
    gn_iters: list[int] = field(default_factory=lambda: [12, 8, 5])  # iteration cap per level
    # the full-resolution (last) level starts from a render of its own at the pose the coarser levels reached, in the
    # compositing order there (true), or from their last trial render, whose order is the solve start's (false: one
    # render less). null: fresh where the solve has no depth term (monocular input): colour alone depends on the
    # order, and carried to the last level it took a monocular video from 0.055 to 0.096 m (on a monocular video);
    # the depth term, which does not, kept RGB-D tracking the same either way
    fresh_finest_order: bool | None = None
    huber_photo: float = 0.1  # Huber threshold of colour residuals (intensity units)
    cutoff_photo: float = 0.3  # colour residuals beyond this are outliers (weight 0)
    huber_depth: float = 0.02  # Huber threshold of depth residuals (metres)
    cutoff_depth: float = 0.1  # depth residuals beyond this are outliers (occlusion edges)
    fd_step_rot: float = 2e-3  # finite-difference step for the Jacobian, radians
    fd_step_trans: float = 2e-3  # ... and as a fraction of the median scene depth
    lm_lambda: float = 1e-3  # initial Levenberg-Marquardt damping
    # the most a Gauss-Newton step is lengthened by what the previous accepted step said of the cost's curvature
    # along it (rrto_slam.optim.lm.stretch_after; 1: plain Levenberg-Marquardt). The tracker's and the window's
    # solves with a depth term; on colour alone (monocular input) the steps stay plain
    step_stretch: float = 1.0
    tol: float = 1e-5  # stop a level when the update is below this (tangent norm) ...
    tol_px: float = 0.0  # ... or moves the image by less than this many pixels of the level (0: tangent norm only)
    # on an image wider than this, the tracker's solves count ``tol_px`` in pixels of an image this wide: the same
    # image motion as a fraction of the width (0.05 px at 160 is 0.2 px at 640; 0: pixels of the image tracked).
    # The window refinement and its alternation with the factor solve keep ``tol_px`` pixels of the image.
    tol_px_width: int = 0
    min_alpha: float = 0.5  # pixels the model covers less than this are not compared
    # gn depth term on the splats lifted from measured depth only (a hole-filled splat carries its neighbours'
    # depth, not geometry)
    measured_depth_only: bool = True
    # gn depth term: a pixel of the target depth is compared only where its 3x3 neighbourhood is measured and spreads
    # by at most this fraction of its depth, stated for a 160-pixel-wide image, times 160 / width on narrower ones
    # (0: every measured pixel; the default preset: 0.05). Next to a depth edge the bilinear look-up
    # blends foreground and background, and its steep slope overstates the cost's curvature: the Gauss-Newton steps
    # came out about half as long as the best along them (tools/gn_steps.py)
    depth_edge: float = 0.0
    # gn: before the pyramid, the start is also tried turned about the camera centre by every combination of these
    # yaw / pitch angles (degrees, both signs); a turned start replaces it when its colour fit at the coarsest
    # level is better by ``start_search_margin``. A hand-held camera's shake turns the gaze by several degrees in
    # one frame, beyond the basin of any motion prior and of the coarsest level. Empty: no search.
    start_search_deg: list[float] = field(default_factory=list)
    start_search_roll_deg: list[float] = field(default_factory=list)  # ... and rolled by these (both signs)
    start_search_margin: float = 0.25
    # failure detection: a solve that moves further than these from its start, or ends with a loss this many
    # times the starting one, is retried from identity with a smaller step, then marked failed
    max_jump_trans: float = 0.5  # fraction of the median scene depth
    max_jump_rot_deg: float = 30.0
    max_loss_rise: float = 1.5


@dataclass
class FeatureConfig:
    """The sparse-feature start of the variants with ``features`` (:mod:`rrto_slam.tracking.features`): ORB at the
    tracking resolution (a small patch: at 160x120 the default 31-pixel one leaves little image; patch and RANSAC
    tolerance grow with a wider image, ``px_width``), Lowe's ratio test, PnP-RANSAC (EPnP hypotheses, then
    Levenberg-Marquardt on the inliers)."""

    max_features: int = 1000
    patch: int = 15  # ORB patch (and border) in pixels
    fast_threshold: int = 7
    ratio: float = 0.8  # Lowe's ratio test
    ransac_px: float = 2.0  # reprojection tolerance of a RANSAC inlier
    min_inliers: int = 15  # fewer: no estimate
    # ``patch`` and ``ransac_px`` count pixels of an image this wide (Intrinsics.pixels_of_width; 0: of the image
    # tracked): at 320x240 a 15-pixel patch and a 2-pixel tolerance of its own pixels lost the PnP estimate on a
    # blurred fast turn of fr1_rpy and the solve missed the turn
    px_width: int = 160


@dataclass
class MappingConfig:
    """docs/design.md section 1 step 5: grow the global model and replay-train it with poses frozen."""

    enabled: bool = True
    replay_iters: int = 10  # Adam steps per new frame
    recent_fraction: float = 0.7  # replay frames drawn from the recent half of the sequence (CF-3DGS)
    insert_alpha: float = 0.5  # pixels rendered with less alpha than this get new Gaussians
    insert_depth_ratio: float = 0.1  # ... or whose rendered depth is off by more than this fraction
    # Gaussian centres come from measured depth and stay put by default: Adam's first steps move every centre by
    # about its learning rate whatever the gradient, which blurs the geometry the window refinement aligns to
    # (on synthetic data, 1e-4 x extent turned window refinement from helping to hurting)
    lr_means: float = 0.0  # scaled by the scene extent
    lr_color: float = 0.0025
    lr_opacity: float = 0.05
    lr_scale: float = 0.005
    lr_quat: float = 0.001
    lambda_ssim: float = 0.2
    densify_every: int = 50  # replay steps between densify / prune rounds
    densify_grad: float = 2e-4  # mean screen-space gradient above which a Gaussian is cloned or split
    prune_opacity: float = 0.005
    max_gaussians: int = 400_000
    # after a window refinement the refined frames' replay poses, and the Gaussians each inserted, follow the
    # refined poses (rigidly, in that camera's frame), so the map stays consistent with the trajectory
    follow_refined: bool = True


BACKWARD_STARTS = ("identity", "inverse_init")


@dataclass
class ReliabilityConfig:
    """docs/design.md section 1 steps 3 and 4: the cycle-consistency confidence and the gate of the warm start."""

    theta0_deg: float = 5.0
    eps: float = 1e-3
    # variants with the feature start: the floor of e_t's normaliser max(|t|, eps) is at least the translation that
    # moves the image by this many pixels at the local model's median depth. A step the image does not resolve is
    # mostly the tracker's own error, and dividing by it made c rise with that error on turns in place (0: the
    # paper's eps alone, which its variants keep)
    eps_px: float = 1.0
    tau_c: float = 0.85
    # where the backward solve starts: "identity" (it knows nothing of the forward solve) or "inverse_init" (the
    # inverse of the forward solve's warm start). A shared start lets both solves stay near it along directions
    # the images do not constrain, so the cycle would close there whatever the error.
    backward_init: str = "identity"
    # the backward solve's stop (``tracking.tol_px``, pixels; null: the forward solve's): c_k compares the two solves'
    # transitions, whose cycle error is tenths of a pixel
    backward_tol_px: float | None = None
    # variants with the feature start: c_k is the cycle term times the feature agreement, the PnP inliers' mean
    # reprojection score exp(-e^2 / (2 sigma^2)) under the tracked transition over the same under PnP's pose, with
    # sigma in pixels of the image tracked (a shared wrong minimum closes the cycle but misses the features; a
    # near miss keeps them a pixel off)
    feature_sigma_px: float = 1.0


@dataclass
class WindowConfig:
    """docs/design.md section 1, step 6: photometric refinement of the last ``size`` poses, anchor and Gaussians
    frozen."""

    size: int = 5  # |W|, stride 1: refined after every frame once at least two poses exist
    lambda_cons: float = 0.1  # weight of L_cons relative to the paper's L_photo (gn rescales it to its own cost)
    adam_iters: int = 30  # N_joint for the adam solver (Tanks and Temples 30, CO3D 100)
    lr: float = 1e-3  # adam step on each pose's se(3) update
    # gn solver: downsampling and iteration cap of each level. Full resolution only: the poses come in converged
    # by the tracker, and a coarse level, where colour outweighs depth, pulls them back along colour's bias
    pyramid: list[int] = field(default_factory=lambda: [1])
    gn_iters: list[int] = field(default_factory=lambda: [5])
    # align the window to the Gaussians inserted up to its anchor only: a frame's own insertion (placed at its
    # committed pose, and what replay fitted to it there) would pull it back to where it was committed
    older_geometry: bool = True
    # the full-resolution level's depth weight in the window (None: tracking.lambda_depth_fine, as the tracker's)
    lambda_depth_fine: float | None = None
    # gn, with a depth term: a pose whose accepted step is below the stop is held where it is for the rest of the
    # solve, which goes on for the others without rendering it again (false, or monocular input: every pose until
    # the stacked step is below the stop)
    hold_converged: bool = False


@dataclass
class GraphConfig:
    """docs/design.md section 1 step 6: the GTSAM fixed-lag smoother (lag = the window)."""

    # photometric refinement / factor solve alternations per frame, at most: the next round is skipped once the factor
    # solve moves no window pose by ``tracking.tol_px`` pixels (0: every round runs)
    rounds: int = 2
    # the alternation has settled once the factor solve moves no window pose by this many pixels of an image
    # ``tracking.tol_px_width`` wide (null: ``tracking.tol_px`` pixels of the image tracked)
    settle_px: float | None = None
    insert_threshold: float = 0.5  # c_k at or above this enters as a between factor, else a weak factor
    # [rotation (rad) x3, translation (scene units) x3]; a tracked transition's sigmas are these / sqrt(c_k)
    base_sigmas: list[float] = field(default_factory=lambda: [0.005, 0.005, 0.005, 0.01, 0.01, 0.01])
    # the window refinement's result (anchor -> each pose) enters with these fixed sigmas
    refine_sigmas: list[float] = field(default_factory=lambda: [0.002, 0.002, 0.002, 0.004, 0.004, 0.004])
    weak_scale: float = 100.0  # a deliberately weak factor: base sigmas times this
    huber: float | None = None  # Huber threshold (in sigmas) on between factors; null = Gaussian


@dataclass
class BundleConfig:
    """Global bundle adjustment of a monocular run over SIFT feature tracks, after the last frame."""

    # monocular input only: the stage runs after the last frame (the variant presets set it: rrto-graph has it)
    enabled: bool = True
    width: int | None = 640  # the features are found at this width, or native where that is narrower (None: native)
    # OpenCV's SIFT, matched to the next `span` frames, an essential matrix per pair
    max_features: int = 4000  # SIFT keypoints per frame
    min_matches: int = 20  # a pair with fewer verified matches adds none
    contrast_threshold: float = 0.04  # OpenCV's SIFT contrast threshold
    root_sift: bool = True  # RootSIFT descriptors (matched by the Hellinger kernel)
    mutual: bool = True  # a match must be each keypoint's nearest neighbour both ways
    ratio: float = 0.8  # Lowe's ratio test
    span: int = 4  # each frame is matched to the next `span` frames
    quadratic: bool = True  # ... and to the frames 2^m ahead beyond them (COLMAP's quadratic overlap)
    verify_px: float = 1.0  # essential-matrix inlier threshold (pixels at the feature size)
    min_track: int = 3  # frames a track must be seen in
    init_px: float = 8.0  # a track whose triangulation at the tracked poses reprojects worse (median) is dropped
    min_parallax_deg: float = 1.0  # a track seen under less parallax fixes no depth, hence no scale: dropped
    min_tracks: int = 50  # fewer usable tracks: the tracked poses stand
    min_frame_tracks: int = 20  # a frame that sees fewer is chained from its neighbours (half of them: no solve)
    huber_px: float = 2.0  # Huber threshold of the projection factors (pixels)
    rotation_sigma: float = 0.005  # rad; a tracked transition's rotation sigma is this / sqrt(c_k)
    min_confidence: float = 0.05  # c_k below this counts as this
    translation_sigma: float = 1.0  # scene units: loose, the tracks place the frames
    # the camera in the solve: "fixed" (as given), "focal" (the focal length refined), "radial" (also k1, k2);
    # null: "focal" where the input's intrinsics are a field-of-view guess, "fixed" where they were given or found
    intrinsics: str | None = None
    focal_sigma: float = 0.2  # the focal length's prior sigma, a fraction of it
    radial_sigma: float = 0.5  # k1, k2's prior sigma
    iterations: int = 100  # Levenberg-Marquardt iterations per solve
    rounds: int = 2  # solves; before each but the first, observations off by more than outlier_px leave
    retriangulations: int = 1  # then every track triangulated again at the refined poses, and `rounds` more solves
    # where a re-triangulation follows, the solves before it take at most this many tracks, evenly spread over them
    # (0: all): from the tracked start the first solve needs tens of iterations, each one's cost grows with the
    # tracks, and every track comes back when they are triangulated again at the poses it found
    first_tracks: int = 1500
    outlier_px: float = 3.0


@dataclass
class LandmarkConfig:
    """Feature landmarks online in the fixed-lag smoother (:mod:`rrto_slam.backend.landmarks`): monocular
    ``rrto-graph`` runs; features found and matched with the bundle adjustment's settings (``bundle.width``, ...)."""

    enabled: bool = True
    # photometric refinement / factor solve alternations per frame where landmarks run (graph.rounds elsewhere): their
    # solve moves the window by about a pixel every frame, so a second round would always run, for no accuracy
    rounds: int = 1
    span: int = 3  # each keyframe is matched with the last `span` keyframes
    min_obs: int = 3  # held keyframes a track must be seen in to become a landmark
    # the widest angle between its rays: at 2 degrees a 40-degree lens's landmarks pulled a synthetic video off (ATE
    # 0.005 -> 0.38 m), at 5 it tracks as without them; the 7-Scenes video's tracker alone 0.038 -> 0.046 m
    min_parallax_deg: float = 5.0
    init_px: float = 2.0  # its triangulation reprojects within this everywhere (pixels at the feature size)
    max_new: int = 200  # landmarks started per keyframe, the most observed first
    gate_px: float = 8.0  # a later keyframe's match enters where the landmark reprojects within this of it
    sigma_px: float = 1.0  # projection factors' sigma (pixels at the feature size)
    huber_px: float = 2.0  # and their Huber threshold


@dataclass
class LoopConfig:
    """Loop closure (:mod:`rrto_slam.backend.loops`): RGB-D runs of the variants with the factor graph."""

    # off by default (the rrto-graph-loops variant turns it on): on TUM fr1_rpy it accepted 5 true edges and moved
    # ATE from 0.0129 to 0.0136 m; 7-Scenes unchanged (no edge accepted)
    enabled: bool = False
    min_gap: int = 15  # a loop candidate is at least this many keyframes older (and older than the window)
    candidates: int = 3  # the older keyframes most like a keyframe that are checked
    min_similarity: float = 0.8  # their thumbnails' correlation, at least
    min_inliers: int = 30  # PnP inliers of the geometric check, at least
    # an edge's c must reach this (and graph.insert_threshold): one edge moves the whole trajectory; on fr1_rpy an
    # edge at c 0.66 was 3 degrees off, those above 0.89 within 1.3
    min_confidence: float = 0.8
    max_drift: float = 0.1  # the shift an edge asks, at most this fraction of the path between its keyframes
    max_turn_deg: float = 15.0  # and the turn it asks, at most
    # both widened by this many of the odometry's own sigmas between the two keyframes (a weak factor's are 100x)
    gate_sigmas: float = 3.0
    sigma_scale: float = 1.0  # a loop edge's sigmas: graph.base_sigmas / sqrt(c) times this
    kernel: float = 3.0  # the Cauchy kernel on loop edges, in sigmas
    max_chi2: float = 22.5  # after the solve, a loop edge farther than this (whitened squared error) is dropped


@dataclass
class GeometricDepthConfig:
    """Monocular depth from flow and triangulation (:mod:`rrto_slam.depth.geometric`)."""

    init_max_frames: int = 12  # frames after the first searched for the initial pair
    init_min_parallax_deg: float = 1.5  # median triangulation angle the initial pair needs
    min_parallax_deg: float = 0.5  # a triangulated pixel needs at least this angle between its rays
    flow_check_px: float = 1.0  # forward-backward flow disagreement beyond this masks a pixel
    ransac_px: float = 1.0  # essential-matrix RANSAC threshold (pixels)
    # on an image wider than this, both thresholds above count pixels of an image this wide: the same angle of view
    # at every size (at 320x240 one pixel of its own masked good flow and the run ended 5x further off; 0: the
    # image's own pixels)
    px_width: int = 160
    min_valid_fraction: float = 0.2  # the initial pair must triangulate at least this fraction of pixels
    coverage_alpha: float = 0.9  # rendered depth is used where the model's alpha reaches this
    baseline_frames: int = 4  # later frames triangulate against the farthest of this many previous frames ...
    min_baseline: float = 0.01  # ... if its camera centre is at least this fraction of the median depth away
    max_scale_disagreement: float = 0.1  # triangulated / rendered depth (median where both exist) must be within
    min_overlap: int = 50  # ... this of 1, checked where at least this many pixels have both


@dataclass
class RefineConfig:
    """``rrto-slam refine`` / ``track --refine-iters``: the Gaussians trained on the tracked frames at another
    resolution with 3DGS's schedule (learning rates, densification, opacity reset, SH degree raised over time)."""

    iters: int = 0  # track --refine-iters: Adam steps after tracking (0: none); refine --iters: default 3000
    resolution: str = "native"  # "native" (the input's own size) or "WxH"
    poses: str = "frozen"  # "joint": the training frames' poses are refined too (the first stays, the gauge)
    poses_from: str = "tracked"  # "reference": the source's reference poses instead (for measuring only)
    sh_degree: int = 0  # the highest spherical-harmonic degree, raised by one every `sh_every` iterations (3DGS)
    sh_every: int = 1000
    # means: 3DGS's 1.6e-4 of the scene extent, decayed exponentially to a hundredth over the run
    lr_means: float = 1.6e-4
    lr_means_final: float = 1.6e-6
    # large steps: on this machine a refinement has a thousand steps where 3DGS has thirty thousand. Opacity and scale
    # at four times 3DGS's rates, colour 0.01 in rgb (the tracking map's 0.0025 times four; 3DGS's 0.0025 on f_dc is
    # 0.0007 in rgb). 7-Scenes dev at 160x120: held-out PSNR 24.5 dB after 300 steps against 23.4 at a quarter of
    # these, 26.5 against 25.6 after 1000 (on 7-Scenes dev). The SH bands learn at a twentieth of colour.
    lr_color: float = 0.01
    lr_opacity: float = 0.2
    lr_scale: float = 0.02
    lr_quat: float = 0.001
    lr_pose: float = 1e-4  # --poses joint: each pose's se(3) update
    lambda_ssim: float = 0.2
    densify_from: int = 500  # densify / prune every `densify_every` iterations from this one ...
    densify_until: float = 0.5  # ... until this fraction of the run (3DGS: 15,000 of 30,000)
    densify_every: int = 100
    densify_grad: float = 2e-4  # mean screen-space gradient (NDC units, 3DGS) above which a Gaussian is cloned / split
    prune_opacity: float = 0.005
    opacity_reset_every: int = 3000  # opacities capped at 0.01 this often while densifying (0: never)
    max_gaussians: int = 1_500_000
    # the starting model of an input with depth: one Gaussian per `lift_stride` pixels lifted from each frame where
    # the model so far does not explain it (the tracking map's insertion rule); 0 picks the smallest stride whose
    # estimate stays within max_gaussians. Input without depth starts from the tracking map.
    lift_stride: int = 0
    checkpoint_every: int = 500  # iterations between checkpoints (0: none)
    score_views: bool = True  # score the source run's held-out views at the end (tools/bench_refine.py: off)


@dataclass
class NetworkDepthConfig:
    """``--depth network:NAME`` (:mod:`rrto_slam.depth.network`); disparity-to-depth constants as CF-3DGS."""

    input_size: int = 518  # short side of the network input (a multiple of 14)
    disparity_scale: float = 0.0305
    disparity_shift: float = 0.15


@dataclass
class Config:
    variant: str = DEFAULT_VARIANT  # the name of the variant preset the stages below came from
    seed: int = 0
    device: str = "cpu"
    backend: str = "auto"
    depth: str = "auto"  # "auto" (sensor when the input has depth, else geometric), "sensor", "geometric",
    # "network:NAME" (a transformers depth model from the local cache or a folder)
    # "auto": chosen from the input (rrto_slam/choices.py: a video's frame rate, the input's size), else the value
    stride: int | str = "auto"  # "auto" or every N-th frame
    max_frames: int | None = None
    resolution: str | None = "auto"  # "auto", "WxH", or null / "native" for the source's own size
    checkpoint_every: int = 10  # tracked frames between checkpoints of a run with --out (0: none)
    eval_views: bool = False  # hold out every 8th frame (4, 12, 20, ...) and score novel views after the run
    # renders without gradients (tracking, the Gauss-Newton window, candidate scores) project with a compiled kernel,
    # and the depth term's look-ups run compiled; false runs the PyTorch reference code (same results to float
    # rounding, slower), which configs/default-v1.yaml keeps to measure speed-ups against
    compiled_kernels: bool = True
    # a second thread fits frame k's local model while frame k is tracked, runs the backward solve while the map
    # takes the frame in, and takes half the window's poses (the kernels release the GIL), and a third reads frame
    # k+1 meanwhile: the same results as one after the other (false), faster
    overlap_stages: bool = True
    # 1: every tracked frame is a keyframe (docs/design.md section 1 for each). N > 1: every N-th tracked frame is a
    # keyframe, which goes through every stage of the variant; each frame between two keyframes is tracked against
    # the last keyframe's local model alone (forward solve), its pose that transition composed with the keyframe's
    # final pose
    keyframe_every: int = 1
    # with keyframe_every > 1: a frame between keyframes whose tracked motion from its keyframe moves the image by more
    # than this (pixels of a 160-pixel-wide image, never fewer than the image's own; at the keyframe's median depth),
    # or whose solve failed, becomes a keyframe itself, so keyframe_every is then the longest interval (0: the
    # interval alone decides)
    keyframe_px: float = 0.0
    stages: StagesConfig = field(default_factory=StagesConfig)  # which steps run: the variant preset's
    local: LocalModelConfig = field(default_factory=LocalModelConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    reliability: ReliabilityConfig = field(default_factory=ReliabilityConfig)
    window: WindowConfig = field(default_factory=WindowConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    bundle: BundleConfig = field(default_factory=BundleConfig)
    landmarks: LandmarkConfig = field(default_factory=LandmarkConfig)
    loops: LoopConfig = field(default_factory=LoopConfig)
    geometric: GeometricDepthConfig = field(default_factory=GeometricDepthConfig)
    network: NetworkDepthConfig = field(default_factory=NetworkDepthConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def fingerprint(self) -> str:
        """A hash of every setting that can change a run's result (all but ``checkpoint_every``): run.json keeps it
        as ``config_hash``, and ``sweep --resume`` reuses a complete run only when its hash is the one asked for."""
        settings = {k: v for k, v in self.to_dict().items() if k != "checkpoint_every"}
        text = json.dumps(settings, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def complete(cfg: Any) -> Any:
    """A config unpickled from an older checkpoint, with every key added since set to its default (in place).

    Unpickling restores the attributes the object had when saved; a field with a ``default_factory`` (a section,
    a list) has no class attribute to fall back on, so code reading a newer key would fail on resume."""
    for f in dataclasses.fields(cfg):
        if f.name not in vars(cfg):
            setattr(cfg, f.name, f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default)
        elif dataclasses.is_dataclass(getattr(cfg, f.name)):
            complete(getattr(cfg, f.name))
    return cfg


def _apply(obj: Any, key: str, value: Any, where: str) -> None:
    parts = key.split(".")
    target = obj
    for p in parts[:-1]:
        if not dataclasses.is_dataclass(target) or not hasattr(target, p):
            raise InputError(f"{where}: unknown configuration key {key!r}")
        target = getattr(target, p)
    name = parts[-1]
    if not dataclasses.is_dataclass(target) or name not in {f.name for f in dataclasses.fields(target)}:
        raise InputError(f"{where}: unknown configuration key {key!r}")
    current = getattr(target, name)
    if dataclasses.is_dataclass(current):
        if not isinstance(value, dict):
            raise InputError(f"{where}: {key!r} is a section; give it a mapping")
        for k, v in value.items():
            _apply(obj, f"{key}.{k}", v, where)
        return
    field_type = next(f.type for f in dataclasses.fields(target) if f.name == name)
    if current is None and isinstance(value, str) and str(field_type).startswith("str"):
        # a text setting unset by default (resolution): its text stays text ("0x0" is no hex number here)
        setattr(target, name, None if value.strip().lower() in ("null", "~", "none", "") else value.strip())
        return
    setattr(target, name, _coerce(current, value, key, where))


AUTO_KEYS = ("stride", "resolution")  # settings that take "auto" beside their own kind of value


def _coerce(current: Any, value: Any, key: str, where: str) -> Any:
    if key in AUTO_KEYS:
        if value == "auto" or (key == "resolution" and (value is None or isinstance(value, str))):
            return value
        if current == "auto":
            current = 1  # stride: a number of frames from here on
    if isinstance(value, str) and not isinstance(current, str):
        try:
            value = yaml.safe_load(value)
        except yaml.YAMLError:
            raise InputError(f"{where}: cannot parse a value for {key!r}: {value!r}") from None
    if isinstance(value, str) and isinstance(current, float):
        try:  # YAML 1.1 reads 1e9 and 1e-3 (no dot in the mantissa) as strings; they are floats here
            value = float(value)
        except ValueError:
            pass
    if current is None or value is None:
        return value
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise InputError(f"{where}: {key!r} must be true or false, got {value!r}")
        return value
    if isinstance(current, int | float) and isinstance(value, int | float) and not isinstance(value, bool):
        return type(current)(value) if isinstance(current, float) or float(value).is_integer() else value
    if isinstance(current, list) and isinstance(value, list):
        return value
    if isinstance(current, str):
        return str(value)
    kind = type(current).__name__
    raise InputError(f"{where}: {key!r} expects {'an' if kind[0] in 'aeiou' else 'a'} {kind}, got {value!r}")


# keys a run recorded before they were removed: read back as nothing (COLMAP's front end left the bundle stage)
REMOVED_KEYS = ("bundle.features", "bundle.colmap_start_below")


def without_removed(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``data`` (a config as a nested dict) without the :data:`REMOVED_KEYS`."""
    out = {}
    for k, v in data.items():
        key = f"{prefix}{k}"
        if key in REMOVED_KEYS:
            continue
        out[k] = without_removed(v, f"{key}.") if isinstance(v, dict) else v
    return out


def config_from_dict(data: dict[str, Any], where: str = "run.json") -> Config:
    """The :class:`Config` a run recorded (``run.json``'s ``config``); keys added since keep their defaults, keys
    removed since (:data:`REMOVED_KEYS`) are dropped."""
    cfg = Config()
    for k, v in without_removed(data).items():
        _apply(cfg, k, v, where)
    validate(cfg)
    return cfg


def preset_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") and p.is_file():
        return p
    cand = CONFIG_DIR / f"{name_or_path}.yaml"
    if cand.is_file():
        return cand
    known = ", ".join(sorted(q.stem for q in CONFIG_DIR.glob("*.yaml")))
    raise InputError(f"{name_or_path}: no such config file or preset (presets: {known})")


def load_config(preset: str | Path | None = "default", overrides: list[str] | None = None,
                variant: str | None = None) -> Config:
    """Defaults, then the variant's preset (``variant``, else the one the preset or ``--set`` names, else
    rrto-graph: ``configs/variants/NAME.yaml`` or a YAML file), then the preset (following ``base:``), then
    ``key=value`` overrides; checked (:func:`validate`)."""
    cfg = Config()
    chain: list[Path] = []
    if preset is not None:
        p = preset_path(preset)
        while p is not None:
            if p in chain:
                raise InputError(f"{p}: 'base:' presets form a cycle")
            chain.append(p)
            data = read_yaml_mapping(p)
            p = preset_path(data["base"]) if data.get("base") else None
    layers = [(str(p), read_yaml_mapping(p)) for p in reversed(chain)]
    items = []
    for item in overrides or []:
        if "=" not in item:
            raise InputError(f"--set expects key=value, got {item!r}")
        k, v = item.split("=", 1)
        items.append((k.strip(), v.strip()))
    named = [str(data["variant"]) for _, data in layers if "variant" in data] + [v for k, v in items if k == "variant"]
    name = variant if variant is not None else (named[-1] if named else DEFAULT_VARIANT)
    path = variant_path(name)
    if path is None:
        raise InputError(f"unknown variant {name!r}; choose one of {', '.join(variant_names())} (or give a variant "
                         "preset's YAML file)")
    stages = read_yaml_mapping(path, "a variant preset")
    for k, v in stages.items():
        _apply(cfg, k, v, str(path))
    cfg.variant = str(stages.get("variant", Path(name).stem))
    for where, data in layers:
        for k, v in data.items():
            if k not in ("base", "variant"):
                _apply(cfg, k, v, where)
    for k, v in items:
        if k != "variant":
            _apply(cfg, k, v, "--set")
    validate(cfg)
    return cfg


SOLVERS = ("gn", "adam")
RENDER_BACKENDS = ("auto", "torch", "cpu", "gsplat")
DEPTH_MODES = ("auto", "sensor", "geometric", "network:NAME")
DEPTH_HELP = ("depth sources: 'sensor' (TUM RGB-D, 7-Scenes, the synthetic generator's exact depth), 'geometric' "
              "(flow and triangulation, the default for input without depth), 'network:NAME' (a transformers depth "
              "model from the local cache or a folder); 'auto' picks sensor where the input has depth")

# key: the values it may take. A tuple lists them; a string names a range (checked by _in_range).
RULES: dict[str, tuple | str] = {
    "backend": RENDER_BACKENDS, "tracking.solver": SOLVERS,
    "reliability.backward_init": BACKWARD_STARTS,
    "seed": "[0, 4294967295]", "stride": ">= 1", "keyframe_every": ">= 1", "keyframe_px": ">= 0",
    "max_frames": ">= 1 or null", "checkpoint_every": ">= 0",
    "geometric.px_width": ">= 0",
    "local.max_iters": ">= 0", "local.opacity": "(0, 1)", "local.scale_factor": "> 0",
    "tracking.lambda_ssim": "[0, 1]", "tracking.lambda_depth": ">= 0", "tracking.lambda_depth_fine": ">= 0 or null",
    "tracking.iters": ">= 0", "tracking.lr": "> 0", "tracking.pyramid": "list of >= 1",
    "tracking.gn_iters": "list of >= 0", "tracking.huber_photo": "> 0", "tracking.cutoff_photo": "> 0",
    "tracking.depth_edge": ">= 0", "tracking.huber_depth": "> 0", "tracking.cutoff_depth": "> 0",
    "tracking.fd_step_rot": "> 0", "tracking.fd_step_trans": "> 0", "tracking.lm_lambda": "> 0", "tracking.tol": ">= 0",
    "tracking.tol_px": ">= 0", "tracking.step_stretch": ">= 1",
    "tracking.tol_px_width": ">= 0", "tracking.min_alpha": "[0, 1]", "tracking.start_search_deg": "list of > 0",
    "tracking.start_search_roll_deg": "list of > 0",
    "tracking.max_jump_trans": "> 0", "tracking.max_jump_rot_deg": "> 0", "tracking.max_loss_rise": ">= 1",
    "reliability.feature_sigma_px": "> 0", "features.max_features": ">= 1", "features.patch": ">= 3",
    "features.fast_threshold": ">= 1", "features.ratio": "(0, 1]", "features.ransac_px": "> 0",
    "features.min_inliers": ">= 4", "features.px_width": ">= 0",
    "mapping.replay_iters": ">= 0", "mapping.recent_fraction": "[0, 1]", "mapping.insert_alpha": "[0, 1]",
    "mapping.densify_every": ">= 1", "mapping.max_gaussians": ">= 1",
    "reliability.theta0_deg": "> 0", "reliability.eps": "> 0", "reliability.eps_px": ">= 0",
    "reliability.tau_c": "[0, 1]", "reliability.backward_tol_px": ">= 0 or null",
    "window.size": ">= 2", "window.lambda_cons": ">= 0", "window.adam_iters": ">= 0", "window.lr": "> 0",
    "window.pyramid": "list of >= 1", "window.gn_iters": "list of >= 0", "window.lambda_depth_fine": ">= 0 or null",
    "graph.rounds": ">= 1", "graph.settle_px": ">= 0 or null", "graph.insert_threshold": "[0, 1]",
    "graph.base_sigmas": "6 of > 0",
    "graph.refine_sigmas": "6 of > 0", "graph.weak_scale": ">= 1", "graph.huber": "> 0 or null",
    "network.input_size": ">= 14",
    "bundle.enabled": (True, False), "stages.consistency": CONSISTENCY,
    "bundle.intrinsics": (None, "fixed", "focal", "radial"),
    "bundle.root_sift": (True, False), "bundle.mutual": (True, False), "bundle.quadratic": (True, False),
    "bundle.width": ">= 16 or null", "bundle.max_features": ">= 8", "bundle.contrast_threshold": "> 0",
    "bundle.ratio": "(0, 1]", "bundle.span": ">= 1", "bundle.min_matches": ">= 8", "bundle.verify_px": "> 0",
    "bundle.min_track": ">= 2", "bundle.init_px": "> 0", "bundle.min_parallax_deg": ">= 0",
    "bundle.min_tracks": ">= 1", "bundle.min_frame_tracks": ">= 0", "bundle.huber_px": "> 0",
    "bundle.rotation_sigma": "> 0",
    "bundle.min_confidence": "(0, 1]", "bundle.translation_sigma": "> 0", "bundle.iterations": ">= 1",
    "bundle.rounds": ">= 1", "bundle.retriangulations": ">= 0", "bundle.first_tracks": ">= 0",
    "bundle.outlier_px": "> 0",
    "bundle.focal_sigma": "> 0", "bundle.radial_sigma": "> 0",
    "landmarks.enabled": (True, False), "landmarks.span": ">= 1",
    "landmarks.rounds": ">= 1", "landmarks.gate_px": "> 0",
    "landmarks.min_obs": ">= 2", "landmarks.min_parallax_deg": ">= 0", "landmarks.init_px": "> 0",
    "landmarks.max_new": ">= 0", "landmarks.sigma_px": "> 0", "landmarks.huber_px": "> 0",
    "loops.enabled": (True, False), "loops.min_gap": ">= 1", "loops.candidates": ">= 1",
    "loops.min_similarity": "[-1, 1]", "loops.min_inliers": ">= 4", "loops.min_confidence": "[0, 1]",
    "loops.max_drift": ">= 0",
    "loops.max_turn_deg": ">= 0", "loops.gate_sigmas": ">= 0",
    "loops.sigma_scale": "> 0", "loops.kernel": "> 0", "loops.max_chi2": "> 0",
    "refine.iters": ">= 0", "refine.poses": ("frozen", "joint"), "refine.poses_from": ("tracked", "reference"),
    "refine.sh_degree": "[0, 3]", "refine.sh_every": ">= 1", "refine.lr_means": ">= 0", "refine.lr_means_final": ">= 0",
    "refine.lr_color": ">= 0", "refine.lr_opacity": ">= 0", "refine.lr_scale": ">= 0", "refine.lr_quat": ">= 0",
    "refine.lr_pose": "> 0", "refine.lambda_ssim": "[0, 1]", "refine.densify_from": ">= 0",
    "refine.densify_until": "[0, 1]", "refine.densify_every": ">= 1", "refine.densify_grad": "> 0",
    "refine.prune_opacity": "[0, 1)", "refine.opacity_reset_every": ">= 0", "refine.max_gaussians": ">= 1",
    "refine.lift_stride": ">= 0", "refine.checkpoint_every": ">= 0",
}


def validate(cfg: Config) -> None:
    """Every enumerated and range-bound setting, checked once when the configuration is loaded (before any input is
    read), with the key and its allowed values in the message."""
    for name in ("motion_prior", "gate", "window", "graph", "features"):
        if not isinstance(getattr(cfg.stages, name), bool):
            raise InputError(f"stages.{name}: {getattr(cfg.stages, name)!r} is not true or false")
    for key, rule in RULES.items():
        value = _get(cfg, key)
        if key in AUTO_KEYS and value == "auto":
            continue
        if isinstance(rule, tuple):
            if value not in rule:
                raise InputError(f"{key}: {value!r} is not one of {', '.join(rule)}")
        elif not _in_range(value, rule):
            raise InputError(f"{key}: {value!r} is out of range (allowed: {rule})")
    for section in ("tracking", "window"):
        levels = _get(cfg, f"{section}.pyramid")
        if len(_get(cfg, f"{section}.gn_iters")) < len(levels) or not levels:  # caps pair with levels in order
            raise InputError(f"{section}.gn_iters: an iteration cap for each level of {section}.pyramid "
                             f"({len(levels)} levels), got {_get(cfg, f'{section}.gn_iters')}")
    if cfg.resolution not in (None, "auto", "native"):
        from rrto_slam.data.sources import parse_resolution

        parse_resolution(str(cfg.resolution))
    parse_depth(cfg.depth)
    if cfg.refine.resolution != "native":
        from rrto_slam.data.sources import parse_resolution

        parse_resolution(str(cfg.refine.resolution))
    if not (cfg.device in ("cpu", "cuda") or re.fullmatch(r"cuda:\d+", cfg.device)):
        raise InputError(f"device: {cfg.device!r} is not one of cpu, cuda, cuda:N")
    if cfg.device != "cpu" and cfg.backend == "cpu":
        raise InputError(f"backend: 'cpu' renders CPU tensors only; with device {cfg.device} use auto, gsplat or torch")


def parse_depth(text: str) -> tuple[str, str | None]:
    """``--depth``: ``(mode, network name or None)``; mode is one of auto, sensor, geometric, network."""
    if text.startswith("network:"):
        name = text[len("network:"):].strip()
        if not name:
            raise InputError("depth: 'network:' needs a model name or folder, e.g. network:depth-anything/"
                             "Depth-Anything-V2-Small-hf")
        return "network", name
    if text not in DEPTH_MODES:
        raise InputError(f"depth: {text!r} is not a depth source; {DEPTH_HELP}")
    return text, None


def _get(cfg: Config, key: str) -> Any:
    for part in key.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _in_range(value: Any, rule: str) -> bool:
    if rule.endswith(" or null"):
        return value is None or _in_range(value, rule[: -len(" or null")])
    if rule.startswith("list of ") or rule.startswith("6 of "):
        count, _, inner = rule.partition(" of ")
        return (isinstance(value, list) and (count == "list" or len(value) == int(count))
                and all(_in_range(v, inner) for v in value))
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return False  # NaN and infinity are in no range (run.json could not even hold them)
    if rule.startswith(("[", "(")):
        lo, hi = (float(x) for x in rule[1:-1].split(","))
        return (lo <= value if rule[0] == "[" else lo < value) and (value <= hi if rule[-1] == "]" else value < hi)
    op, bound = rule.split()
    return {">=": value >= float(bound), ">": value > float(bound)}[op]


def read_yaml_mapping(path: Path, what: str = "a config file") -> dict[str, Any]:
    """A YAML file that must hold a mapping (a preset, a suite); anything else is one :class:`InputError`."""
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not valid YAML ({yaml_problem(exc)})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: {what} must be a mapping of keys to values")
    return data


def yaml_problem(exc: yaml.YAMLError) -> str:
    """A YAML error in one line: where and what (PyYAML's own message spans several, with a caret drawing)."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or type(exc).__name__
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    context = getattr(exc, "context", None)
    return f"{where}{problem}" + (f" ({context})" if context else "")
