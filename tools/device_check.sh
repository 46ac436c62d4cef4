#!/bin/sh
# The check of `--device cuda` on a machine with a CUDA GPU: one short script, results as JSON lines on stdout
# (and the run folders under $OUT when set). Run from the repository root with the project installed:
#
#     sh tools/device_check.sh              # FRAMES=30 by default: 7-Scenes dev at 640x480, stride 5
#
# 1. what the machine has (torch, CUDA, the card, gsplat); 2. the gsplat parity test and the device tests;
# 3. the renderer's speed on the GPU beside the CPU kernels (160x120 and 640x480); 4. 7-Scenes dev tracked on the GPU
# at 160x120 and at 640x480 (seconds per frame, ATE, stage seconds).
set -u
PY=${PY:-python3}
FRAMES=${FRAMES:-30}
DATA=${DATA:-../shared/data/7scenes-redkitchen-dev}
OUT=${OUT:-$(mktemp -d)}
$PY - <<'PYEOF'
import json, torch
try:
    import gsplat
    gs = gsplat.__version__
except Exception as exc:  # noqa: BLE001
    gs = f"unavailable ({type(exc).__name__}: {exc})"
cuda = torch.cuda.is_available()
print(json.dumps({"check": "machine", "torch": torch.__version__, "cuda": cuda, "gsplat": gs,
                  "card": torch.cuda.get_device_name(0) if cuda else None}))
PYEOF
$PY -m pytest -q -p no:cacheprovider tests/test_gsplat_backend.py tests/test_device.py 2>&1 | tail -3
$PY tools/bench_render.py --backends cpu,gsplat --runs 5
$PY tools/bench_render.py --backends cpu,gsplat --width 640 --height 480 --runs 3
for res in 160x120 640x480; do
    $PY tools/bench_tracking.py "$DATA" --presets default --stride 5 --max-frames "$FRAMES" --resolution "$res" \
        --set device=cuda --out "$OUT/cuda-$res"
done
