#!/usr/bin/env python3
"""A screenshot of ``rrto-slam view RUN`` in headless Chromium, and the viewer's scene tree.

Starts the viewer on a free port in this process, opens it in Debian's ``chromium`` (software WebGL:
``--headless --no-sandbox --use-gl=swiftshader``), writes the screenshot and prints one JSON line: ``url``,
``screenshot``, ``nodes`` (viser's scene-tree node names the viewer made) and ``browser``. The README's
docs/viewer.png comes from it:

    python tools/viewer_screenshot.py RUN --out docs/viewer.png [--size 1000x640]
"""

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BROWSERS = ("chromium", "chromium-browser", "google-chrome")


def find_browser() -> str | None:
    return next((p for p in map(shutil.which, BROWSERS) if p), None)


def shoot(browser: str, url: str, out: Path, width: int, height: int, ready_text: str = "between factors",
          timeout: float = 120.0) -> None:
    """Open ``url`` in headless ``browser`` and save a screenshot once the page shows ``ready_text`` (the viewer's
    panel has arrived over its websocket) and the drawing has settled (5 s, then three equal shots).
    Driven over the DevTools protocol: Chromium's own ``--screenshot`` fires on virtual time, before a websocket's
    scene arrives."""
    import base64
    import re
    import tempfile
    import urllib.request

    from websockets.sync.client import connect

    profile = tempfile.mkdtemp(prefix="rrto-chromium-")
    cmd = [browser, "--headless", "--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
           "--hide-scrollbars", f"--window-size={width},{height}", "--remote-debugging-port=0",
           f"--user-data-dir={profile}", "about:blank"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + timeout
    try:
        endpoint = None
        while endpoint is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line and proc.poll() is not None:
                raise RuntimeError(f"{browser} exited ({proc.returncode}) before its DevTools endpoint was up")
            m = re.search(r"DevTools listening on (ws://\S+)", line)
            endpoint = m.group(1) if m else None
        browser_port = endpoint.split("/")[2]
        with urllib.request.urlopen(f"http://{browser_port}/json/list", timeout=10) as r:
            page = next(t for t in json.loads(r.read()) if t["type"] == "page")
        with connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=10) as ws:
            ids = iter(range(1, 1 << 30))

            def call(method: str, **params):
                n = next(ids)
                ws.send(json.dumps({"id": n, "method": method, "params": params}))
                while True:
                    msg = json.loads(ws.recv(timeout=max(1.0, deadline - time.monotonic())))
                    if msg.get("id") == n:
                        return msg.get("result", {})

            call("Page.enable")
            call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
            call("Page.navigate", url=url)
            probe = f"document.body && document.body.innerText.includes({json.dumps(ready_text)})"
            while not call("Runtime.evaluate", expression=probe, returnByValue=True)["result"].get("value"):
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{url}: the page never showed {ready_text!r}")
                time.sleep(0.5)
            # software WebGL takes a while over the splats (longer on a loaded machine): give it 5 s, then shoot
            # until three shots a second apart are the same
            time.sleep(5.0)
            shots: list = []
            while len(shots) < 3 or len(set(shots[-3:])) > 1:
                if time.monotonic() > deadline:
                    break
                time.sleep(1.0)
                shots.append(call("Page.captureScreenshot", format="png")["data"])
            shot = shots[-1]
        out.write_bytes(base64.b64decode(shot))
    finally:
        proc.kill()
        proc.wait()
        shutil.rmtree(profile, ignore_errors=True)


def main() -> int:
    from rrto_slam.viewer import RunViewer, load_run_scene

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--size", default="1000x640")
    args = ap.parse_args()
    browser = find_browser()
    if browser is None:
        print(f"no browser found ({', '.join(BROWSERS)}); tools/install_system_deps.sh installs chromium",
              file=sys.stderr)
        return 3
    width, height = (int(v) for v in args.size.split("x"))
    viewer = RunViewer()
    try:
        viewer.show(load_run_scene(args.run))
        args.out.parent.mkdir(parents=True, exist_ok=True)
        shoot(browser, viewer.url, args.out.resolve(), width, height)
        print(json.dumps({"url": viewer.url, "screenshot": str(args.out), "nodes": viewer.node_names(),
                          "browser": browser}))
    finally:
        viewer.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
