#!/usr/bin/env python3
"""What ``track --view`` costs: the same run without and with the live viewer, one JSON line each.

With the viewer, a websocket client stays connected for the whole run and takes every message the viewer sends (as
a browser tab does; the browser's own drawing, which runs in its process and on the user's GPU, is not counted).
One invocation, one after the other, so the ratio comes from one machine in one session:

    python tools/bench_viewer.py $DATA/7scenes-redkitchen-dev --stride 5 --max-frames 20 \\
        --resolution 160x120
"""

import argparse
import json
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def drain(url: str, stop: threading.Event, received: list) -> None:
    import viser
    from websockets.sync.client import connect

    # the subprotocol names the client's viser version, as the page does
    with connect(url.replace("http://", "ws://"), max_size=None, open_timeout=10,
                 subprotocols=[f"viser-v{viser.__version__}"]) as ws:
        while not stop.is_set():
            try:
                received.append(len(ws.recv(timeout=0.5)))
            except TimeoutError:
                continue


def main() -> int:
    import rrto_slam  # noqa: F401  (sets the thread policy before torch loads its OpenMP runtime)
    from rrto_slam.config import load_config
    from rrto_slam.data import open_source
    from rrto_slam.pipeline import track_sequence
    from rrto_slam.viewer import LiveViewer

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("input")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--max-frames", type=int, default=20)
    ap.add_argument("--resolution", default="160x120")
    ap.add_argument("--config", default="default")
    args = ap.parse_args()
    w, h = (int(v) for v in args.resolution.split("x"))
    cfg = load_config(args.config)
    warm = open_source(args.input, stride=args.stride, max_frames=2, resolution=(w, h))
    track_sequence(warm, cfg, None, progress=False)  # compiled kernels and caches warm before either run
    first = None
    for mode in ("without", "with"):
        src = open_source(args.input, stride=args.stride, max_frames=args.max_frames, resolution=(w, h))
        viewer, stop, received, client = None, threading.Event(), [], None
        if mode == "with":
            viewer = LiveViewer()
            client = threading.Thread(target=drain, args=(viewer.url, stop, received), daemon=True)
            client.start()
            time.sleep(1.0)
        t = time.perf_counter()
        res = track_sequence(src, cfg, None, progress=False, on_frame=viewer)
        spf = (time.perf_counter() - t) / len(res.poses_c2w)
        if viewer is not None:
            stop.set()
            client.join(timeout=5)
            viewer.stop()
        first = first or spf
        print(json.dumps({"viewer": mode, "frames": len(res.poses_c2w), "seconds_per_frame": spf,
                          "slowdown_vs_without": spf / first, "messages": len(received),
                          "megabytes_sent": sum(received) / 1e6, "ate_rmse": res.summary.get("ate_rmse")}),
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
