"""``rrto-slam view RUN``: a run in the browser, on viser.

What it shows (node names in viser's scene tree):

- ``/map/<first>-<last>``: the global Gaussian model as splats (``gaussians.ply``), one node per stretch of frames
  by the frame that inserted each Gaussian, so that the time slider shows the map as it was at frame k;
- ``/cameras/<k>``: each tracked camera as a frustum with its frame as a thumbnail, coloured by c_k (red = not
  reliable, green = reliable; grey: the first frame, which has no transition); a click shows the frame in the
  panel;
- ``/loops``: the loop edges run.json accepts (``loops.edges``), each a segment between its two cameras;
- ``/trajectory`` and, where the run's input has reference poses, ``/reference``: the reference after the same
  Sim(3) alignment ``eval`` uses, brought into the run's frame (the splats stay where the run put them);
- a panel with the run's numbers (ATE, s/frame, between and weak factors), the c_k colour bar with the factor
  threshold marked, the time slider and the clicked frame.

The world is the run's: the first camera's axes, y down (OpenCV), so the viewer's up is -y.
"""

from __future__ import annotations

import contextlib
import io
import logging
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rrto_slam.devices import to_host
from rrto_slam.errors import InputError

log = logging.getLogger(__name__)

MAP_NODES = 24  # at most this many map stretches (time-slider steps of the model)


@dataclass
class RunScene:
    """What the viewer shows of a run folder, read once (no server needed)."""

    name: str
    poses_c2w: np.ndarray  # (N, 4, 4) tracked cameras
    confidences: list  # c_k per frame (None: the first frame, or a variant without c_k)
    threshold: float  # c_k at or above it enters the graph as a between factor
    width: int
    height: int
    fy: float
    numbers: dict  # label -> value, for the panel
    centers: np.ndarray | None = None  # (M, 3) Gaussians
    covariances: np.ndarray | None = None  # (M, 3, 3)
    rgbs: np.ndarray | None = None  # (M, 3) in [0, 1]
    opacities: np.ndarray | None = None  # (M, 1)
    born: np.ndarray | None = None  # (M,) tracked frame that inserted each Gaussian
    reference_c2w: np.ndarray | None = None  # (N, 4, 4) aligned into the run's frame, where it has one
    thumbnails: list = field(default_factory=list)  # (h, w, 3) uint8 per frame, or empty
    loops: list = field(default_factory=list)  # (frame a, frame b) of each accepted loop edge

    def map_stretches(self) -> list[tuple[int, int]]:
        """(first, last) frames of each map node: ``MAP_NODES`` stretches at most."""
        n = len(self.poses_c2w)
        step = max(1, -(-n // MAP_NODES))
        return [(a, min(a + step, n) - 1) for a in range(0, n, step)]


def load_run_scene(run: Path, thumbnails: bool = True) -> RunScene:
    """Read a run folder: trajectory, frames.csv, run.json, gaussians.ply, the reference where the input has one."""
    import csv

    from rrto_slam.file_interface import read_gaussian_frames, read_gaussian_ply, read_tum_trajectory
    from rrto_slam.run_folder import FRAMES_CSV, GAUSSIANS, TRAJECTORY, RunFolder

    folder = RunFolder(run)
    meta = folder.read_meta()
    if meta is None or not folder.file(TRAJECTORY).is_file():
        raise InputError(f"{run}: not a run folder with a trajectory (run.json and trajectory.txt)")
    _, poses = read_tum_trajectory(folder.file(TRAJECTORY))
    conf: list = [None] * len(poses)
    loops: list = []
    if folder.file(FRAMES_CSV).is_file():
        with open(folder.file(FRAMES_CSV), newline="") as f:
            rows = list(csv.DictReader(f))
        conf = [_number(r.get("confidence")) for r in rows][: len(poses)]
        conf += [None] * (len(poses) - len(conf))
        keys = [i for i, r in enumerate(rows) if r.get("keyframe", "True") == "True"]
        loops = [(keys[e["from"]], keys[e["to"]]) for e in (meta.get("loops") or {}).get("edges", [])
                 if max(e["from"], e["to"]) < len(keys)]
    src_spec = meta.get("source", {})
    w, h = src_spec.get("resolution", [160, 120])
    fy = src_spec.get("intrinsics", [w, w, w / 2, h / 2])[1]
    cfg = meta.get("config", {})
    scene = RunScene(Path(run).name, poses, conf, float(cfg.get("graph", {}).get("insert_threshold", 0.5)),
                     int(w), int(h), float(fy), _numbers(meta))
    scene.loops = [(a, b) for a, b in loops if max(a, b) < len(poses)]
    if folder.file(GAUSSIANS).is_file():
        cloud = read_gaussian_ply(folder.file(GAUSSIANS))
        scene.centers, scene.covariances, scene.rgbs, scene.opacities = _splats(cloud)
        scene.born = read_gaussian_frames(folder.file(GAUSSIANS))
    try:
        src = folder.reopen_source()
    except (InputError, OSError) as exc:
        log.warning("%s: the run's input cannot be opened (%s): no thumbnails, no reference", run, exc)
        return scene
    if thumbnails:
        scene.thumbnails = [_thumbnail(frame.rgb) for frame in _tracked_frames(src, folder)]
    if src.has_poses:
        _add_reference(scene, src, folder)
    return scene


def _number(text) -> float | None:
    try:
        v = float(text)
    except (TypeError, ValueError):
        return None
    return v if np.isfinite(v) else None


def _numbers(meta: dict) -> dict:
    t = meta.get("transitions", {})
    out = {"variant": meta.get("variant"), "status": meta.get("status"),
           "frames": meta.get("frames_tracked"), "s/frame": meta.get("seconds_per_frame"),
           "between factors": t.get("between_factors"), "weak factors": t.get("weak_factors"),
           "loop edges": (meta.get("loops") or {}).get("accepted")}
    return {k: v for k, v in out.items() if v is not None}


def _splats(cloud):
    """Centres, covariances (R S^2 R^T), colours and opacities of a GaussianCloud, as viser takes them."""
    import torch

    from rrto_slam.geometry import quat_to_rotmat

    cloud = cloud.detach().to("cpu")  # the viewer's arrays: on the host
    q = cloud.quats.double()
    q = q / q.norm(dim=-1, keepdim=True)
    rot = quat_to_rotmat(torch.cat([q[:, 1:], q[:, :1]], dim=-1)).numpy()  # stored (w, x, y, z)
    s2 = np.exp(2.0 * cloud.log_scales.double().numpy())
    cov = np.einsum("nij,nj,nkj->nik", rot, s2, rot)
    opacity = 1.0 / (1.0 + np.exp(-cloud.opacity_logits.double().numpy()))
    return (cloud.means.double().numpy(), cov, np.clip(cloud.colors.double().numpy(), 0, 1), opacity[:, None])


def _tracked_frames(src, folder):
    """The frames the run tracked, in order (held-out views are not among them)."""
    held = set(folder.held_out_positions())
    return (src[k] for k in range(len(src)) if k not in held)


def _thumbnail(rgb: np.ndarray, width: int = 160) -> np.ndarray:
    import cv2

    img = np.clip(np.rint(np.asarray(rgb) * 255.0), 0, 255).astype(np.uint8)
    if img.shape[1] > width:
        img = cv2.resize(img, (width, round(img.shape[0] * width / img.shape[1])), interpolation=cv2.INTER_AREA)
    return img


def _add_reference(scene: RunScene, src, folder) -> None:
    """The reference, Sim(3)-aligned onto the run's cameras (the inverse of eval's alignment), and the ATE."""
    from rrto_slam.evaluation import align_trajectory, evaluate_frames

    held = set(folder.held_out_positions())
    ref = [r for k, r in enumerate(src.frame_references()) if k not in held][: len(scene.poses_c2w)]
    keep = [k for k, r in enumerate(ref) if r is not None]
    if len(keep) < 3 or len(ref) != len(scene.poses_c2w):
        return
    aligned = np.full((len(ref), 4, 4), np.nan)
    aligned[keep] = align_trajectory(np.stack([ref[k] for k in keep]), scene.poses_c2w[keep], "sim3")
    scene.reference_c2w = aligned
    scene.numbers["ATE (m, Sim(3))"] = evaluate_frames(scene.poses_c2w, ref).get("ate_rmse")


def confidence_colour(c: float | None) -> tuple[int, int, int]:
    """Red (c = 0, not reliable) through yellow to green (c = 1); grey for no c_k."""
    if c is None:
        return (150, 150, 150)
    c = float(np.clip(c, 0.0, 1.0))
    return (int(round(255 * min(1.0, 2 * (1 - c)))), int(round(200 * min(1.0, 2 * c))), 40)


def colour_bar(threshold: float, width: int = 240, height: int = 28) -> np.ndarray:
    """The c_k colour bar with the factor threshold as a black mark."""
    bar = np.zeros((height, width, 3), np.uint8)
    for x in range(width):
        bar[:, x] = confidence_colour(x / (width - 1))
    t = int(round(threshold * (width - 1)))
    bar[:, max(0, t - 1): t + 2] = 0
    return bar


def _wxyz(rot: np.ndarray) -> np.ndarray:
    import torch

    from rrto_slam.geometry import rotmat_to_quat

    q = rotmat_to_quat(torch.from_numpy(np.ascontiguousarray(rot, np.float64))).numpy()  # (x, y, z, w)
    return np.r_[q[3], q[:3]]


class RunViewer:
    """A viser server showing one :class:`RunScene`; ``node_names()`` lists what it put in the scene tree."""

    def __init__(self, host: str = "127.0.0.1", port: int | None = None):
        import viser

        if port is not None and not 0 <= port <= 65535:
            raise InputError(f"--port {port}: a port is a number from 0 to 65535 (0: any free port)")
        if port is not None and not _free(host, port):  # viser itself would move to another port unasked
            raise InputError(f"--port {port}: cannot listen on {host}:{port} (in use, or not this machine's "
                             "address); leave --port out for the first free port from 8080")
        self.host = host
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: view prints its own line
            self.server = viser.ViserServer(host=host, port=first_free_port(host) if port is None else port,
                                            verbose=False)
        self.port = self.server.get_port()
        self.server.scene.set_up_direction("-y")
        self.nodes: dict[str, object] = {}

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def node_names(self) -> list[str]:
        return sorted(self.nodes)

    def show(self, scene: RunScene) -> None:
        s = self.server.scene
        n = len(scene.poses_c2w)
        centres = scene.poses_c2w[:, :3, 3]
        extent = _extent(centres)
        size = _frustum_size(centres)
        if scene.centers is not None:
            born = scene.born if scene.born is not None else np.zeros(len(scene.centers), np.int64)
            for a, b in scene.map_stretches():
                sel = (born >= a) & (born <= b) if a > 0 else born <= b
                if sel.any():
                    name = f"/map/{a:05d}-{b:05d}"
                    self.nodes[name] = s.add_gaussian_splats(name, scene.centers[sel].astype(np.float32),
                                                             scene.covariances[sel].astype(np.float32),
                                                             scene.rgbs[sel].astype(np.float32),
                                                             scene.opacities[sel].astype(np.float32))
        for k, pose in enumerate(scene.poses_c2w):
            self._camera(k, pose, scene.confidences[k], scene.thumbnails[k] if k < len(scene.thumbnails) else None,
                         (scene.width, scene.height, scene.fy), size)
        if n > 1:
            self.nodes["/trajectory"] = s.add_line_segments("/trajectory", _segments(centres), (40, 90, 220),
                                                            thickness=0.03 * size)
        if scene.loops:
            pairs = np.array([[centres[a], centres[b]] for a, b in scene.loops], np.float32)
            self.nodes["/loops"] = s.add_line_segments("/loops", pairs, (240, 140, 20), thickness=0.03 * size)
        if scene.reference_c2w is not None:
            ref = scene.reference_c2w[:, :3, 3]
            self.nodes["/reference"] = s.add_line_segments("/reference", _segments(ref), (20, 20, 20),
                                                            thickness=0.03 * size)
        self._aim(scene.poses_c2w[0], np.median(scene.centers, axis=0) if scene.centers is not None else None, extent)
        self._panel(scene)

    def _camera(self, k: int, pose_c2w: np.ndarray, c: float | None, thumb: np.ndarray | None, camera: tuple,
                size: float) -> None:
        """Frustum ``/cameras/<k>`` (added again under the same name, it replaces the one there)."""
        w, h, fy = camera
        name = f"/cameras/{k:05d}"
        handle = self.server.scene.add_camera_frustum(
            name, fov=2.0 * np.arctan(h / (2.0 * fy)), aspect=w / h, scale=size, thickness=0.08 * size,
            color=confidence_colour(c), image=thumb, format="jpeg", wxyz=_wxyz(pose_c2w[:3, :3]),
            position=pose_c2w[:3, 3])
        if thumb is not None:
            handle.on_click(lambda _event, thumb=thumb: self._show_frame(thumb))
        self.nodes[name] = handle

    def _aim(self, first: np.ndarray, target: np.ndarray | None, extent: float) -> None:
        """Open just behind and above the first camera, looking at the middle of the map (from much further, the
        splats of a low-resolution map cover less than a pixel each and the viewer's anti-aliasing fades them)."""
        target = first[:3, 3] if target is None else target
        reach = max(extent, 0.5 * float(np.linalg.norm(target - first[:3, 3])), 0.1)
        back, up = -first[:3, 2], -first[:3, 1]  # the camera's -z and -y (OpenCV axes)
        cam = self.server.initial_camera
        cam.position = tuple(first[:3, 3] + 0.6 * reach * back + 0.3 * reach * up)
        cam.look_at = tuple(target)
        cam.up = tuple(up)

    def _panel(self, scene: RunScene) -> None:
        gui = self.server.gui
        lines = [f"**{scene.name}**", ""]
        for label, value in scene.numbers.items():
            text = f"{value:.4f}" if isinstance(value, float) and label.startswith("ATE") else (
                f"{value:.2f}" if isinstance(value, float) else str(value))
            lines.append(f"- {label}: {text}")
        gui.add_markdown("\n".join(lines))
        gui.add_markdown(f"c_k: red = not reliable, green = reliable; the mark is the factor threshold "
                         f"{scene.threshold:.2f}")
        gui.add_image(colour_bar(scene.threshold), label="c_k")
        n = len(scene.poses_c2w)
        slider = gui.add_slider("frame", 0, max(n - 1, 1), 1, n - 1)

        @slider.on_update
        def _(_event) -> None:
            self.show_until(int(slider.value))

        self._frame = gui.add_image(scene.thumbnails[-1] if scene.thumbnails else np.zeros((8, 8, 3), np.uint8),
                                    label="frame (click a camera)")

    def _show_frame(self, image: np.ndarray) -> None:
        self._frame.image = image

    def show_until(self, frame: int) -> None:
        """The model and cameras as they were at ``frame``."""
        for name, handle in self.nodes.items():
            if name.startswith("/cameras/"):
                handle.visible = int(name.rsplit("/", 1)[1]) <= frame
            elif name.startswith("/map/"):
                handle.visible = int(name.rsplit("/", 1)[1].split("-")[0]) <= frame

    def stop(self) -> None:
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()


class LiveViewer(RunViewer):
    """``track --view``: the run as it is tracked. Called after each tracked frame (``on_frame`` of
    :func:`~rrto_slam.pipeline.track_sequence`): the new camera, and those the window refinement moved; the map
    every ``map_every`` frames; the frame beside the map's render at its pose; the numbers so far."""

    def __init__(self, host: str = "127.0.0.1", port: int | None = None, map_every: int = 5,
                 threshold: float = 0.5):
        super().__init__(host, port)
        self.map_every, self.threshold = map_every, threshold
        self.thumbs: list[np.ndarray] = []
        gui = self.server.gui
        self._numbers = gui.add_markdown("**tracking**")
        gui.add_markdown(f"c_k: red = not reliable, green = reliable; the mark is the factor threshold "
                         f"{threshold:.2f}")
        gui.add_image(colour_bar(threshold), label="c_k")
        self._frame = gui.add_image(np.zeros((8, 16, 3), np.uint8), label="frame | the map's render there")
        self._size = None

    def __call__(self, tracker, rec, frame) -> None:
        import torch

        from rrto_slam.render import render

        records = tracker.records
        k = len(records) - 1
        cam = tracker.cam
        self.tracker = tracker
        self.thumbs += [None] * (k - len(self.thumbs))  # a resumed run: the frames before it have no thumbnail
        self.thumbs.append(_thumbnail(frame.rgb))
        poses = {i: np.linalg.inv(records[i].pose.double().numpy()) for i in range(max(0, k - tracker.cfg.window.size),
                                                                                    k + 1)}
        if self._size is None or k % self.map_every == 0:
            self._size = _frustum_size(np.stack([np.linalg.inv(r.pose.double().numpy())[:3, 3] for r in records]))
        for i, pose in poses.items():  # the new camera and the window's, which refinement moved
            self._camera(i, pose, records[i].confidence, self.thumbs[i], (cam.width, cam.height, cam.fy), self._size)
        cloud = tracker.gmap.cloud if tracker.gmap is not None else None
        if cloud is not None and (k % self.map_every == 0):
            self._map(cloud)
            if k == 0:
                self._aim(poses[0], np.median(to_host(cloud.means), axis=0), 1.0)
        if cloud is not None:
            with torch.no_grad():
                out = render(cloud.detach(), cam, rec.pose.to(torch.float32), backend=tracker.cfg.backend,
                             compiled=tracker.cfg.compiled_kernels)
            side = _thumbnail(to_host(out.rgb.clamp(0, 1)))
            if side.shape == self.thumbs[-1].shape:
                self._show_frame(np.concatenate([self.thumbs[-1], side], axis=1))
        spent = sum(tracker.timings.values())
        self._numbers.content = (f"**tracking**: frame {k + 1}" + (f" of {tracker.n_frames}" if tracker.n_frames
                                                                     else "")
                                 + f"\n\n- s/frame: {spent / (k + 1):.2f}\n- variant: {tracker.cfg.variant}")

    def finish(self) -> None:
        """The final poses of every camera and the final map."""
        tracker = getattr(self, "tracker", None)
        if tracker is None:
            return
        cam = tracker.cam
        for i, r in enumerate(tracker.records):
            self._camera(i, np.linalg.inv(r.pose.double().numpy()), r.confidence,
                         self.thumbs[i] if i < len(self.thumbs) else None,
                         (cam.width, cam.height, cam.fy), self._size or 0.05)
        if tracker.gmap is not None and tracker.gmap.cloud is not None:
            self._map(tracker.gmap.cloud)

    def _map(self, cloud) -> None:
        centers, cov, rgbs, opacities = _splats(cloud.detach())
        self.nodes["/map/live"] = self.server.scene.add_gaussian_splats(
            "/map/live", centers.astype(np.float32), cov.astype(np.float32), rgbs.astype(np.float32),
            opacities.astype(np.float32))


def _extent(centres: np.ndarray) -> float:
    """The diagonal of the cameras' bounding box (1 for a single camera)."""
    return float(np.linalg.norm(np.ptp(centres, axis=0))) if len(centres) > 1 else 1.0


def _frustum_size(centres: np.ndarray) -> float:
    return max(0.02, 0.06 * _extent(centres))


def _segments(points: np.ndarray) -> np.ndarray:
    ok = np.isfinite(points).all(axis=1)
    pairs = [(points[k], points[k + 1]) for k in range(len(points) - 1) if ok[k] and ok[k + 1]]
    return np.asarray(pairs, np.float32).reshape(-1, 2, 3)


def _free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


def first_free_port(host: str = "127.0.0.1", start: int = 8080, tries: int = 100) -> int:
    for port in range(start, start + tries):
        if _free(host, port):
            return port
    raise InputError(f"no free port on {host} from {start} to {start + tries - 1}; give --port")


def view(run: Path, host: str = "127.0.0.1", port: int | None = None) -> int:
    """``rrto-slam view``: serve until Ctrl-C (exit 0)."""
    scene = load_run_scene(run)
    viewer = RunViewer(host, port)
    try:
        viewer.show(scene)
        serve_until_interrupted(f"rrto-slam: viewing {run} at {viewer.url} (Ctrl-C to stop)")
    finally:
        viewer.stop()
    return 0


def serve_until_interrupted(message: str) -> None:
    """Print ``message``, then wait (the viewer's threads serve) until Ctrl-C or SIGTERM: a Ctrl-C as soon as the
    message is out ends it just the same."""
    try:
        print(message, flush=True)
        while True:
            time.sleep(0.5)  # short sleeps: the server's threads starve while this thread blocks in one long wait
    except KeyboardInterrupt:
        pass
