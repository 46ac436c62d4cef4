"""The ``rrto-slam`` command line: a thin shell over the library.

Errors the user can fix (bad paths, malformed files, impossible settings) end in one line on stderr and a
non-zero exit code (2 for bad input, 1 otherwise); ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from rrto_slam import __version__
from rrto_slam.errors import RrtoError

log = logging.getLogger("rrto_slam")


def _cmd_synth(args: argparse.Namespace) -> int:
    from rrto_slam.synthetic import write_sequence

    meta = write_sequence(args.out, args.frames, args.width, args.height, args.seed, args.motion,
                          video=not args.no_video)
    print(json.dumps({"out": str(args.out), **meta}))
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from rrto_slam.camera import Intrinsics
    from rrto_slam.data import open_source, parse_resolution

    resolution = parse_resolution(args.resolution) if args.resolution else None
    src = open_source(args.input, stride=args.stride, max_frames=args.max_frames, resolution=resolution)
    if args.intrinsics:
        src = open_source(args.input, stride=args.stride, max_frames=args.max_frames, resolution=resolution,
                          intrinsics=Intrinsics.parse(args.intrinsics, *src.resolution))
    first = src[0]
    print(json.dumps({
        "source": src.kind, "path": str(src.path), "frames": len(src), "resolution": list(src.resolution),
        "intrinsics": src.intrinsics.to_string(), "depth": src.has_depth, "poses": src.has_poses,
        "first_timestamp": first.timestamp,
    }))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rrto-slam", description="COLMAP-free tracking and 3D Gaussian Splatting")
    ap.add_argument("--version", action="version", version=f"rrto-slam {__version__}")
    ap.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("synth", help="render a synthetic textured-room sequence with exact ground truth")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--motion", choices=("smooth", "jerky"), default="smooth")
    p.add_argument("--no-video", action="store_true")
    p.set_defaults(func=_cmd_synth)

    p = sub.add_parser("info", help="describe what an input path holds (source kind, frames, intrinsics)")
    p.add_argument("input", type=Path)
    p.add_argument("--stride", type=int, default=1)
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--resolution", default=None, help="WxH tracking resolution")
    p.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy at the tracking resolution")
    p.set_defaults(func=_cmd_info)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.INFO,
                        format="rrto-slam: %(levelname)s: %(message)s")
    try:
        return args.func(args)
    except RrtoError as exc:
        if args.debug:
            raise
        print(f"rrto-slam: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("rrto-slam: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
