"""Render a dashboard recording to a PNG with the native Rerun viewer under a virtual X display.

    python scripts/dashboard_screenshot.py RECORDING.rrd docs/img/dashboard.png [--size 1600x1000]

Needs ``Xvfb`` and a Vulkan driver (Debian: ``apt-get install xvfb mesa-vulkan-drivers``; the
viewer then renders on the CPU with lavapipe, which takes about a minute). The viewer opens the
recording with the blueprint the services sent, lays it out, saves the PNG and quits.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from etpo.shared.rerun_process import rerun_executable  # noqa: E402


def _free_display() -> int:
    for n in range(90, 200):
        if not Path(f"/tmp/.X11-unix/X{n}").exists() and not Path(f"/tmp/.X{n}-lock").exists():
            return n
    raise SystemExit("no free X display number between :90 and :199")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("recording", type=Path)
    p.add_argument("output", type=Path)
    p.add_argument("--size", default="1600x1000", help="window size in logical points (WxH)")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds to wait for the viewer")
    args = p.parse_args()
    if shutil.which("Xvfb") is None:
        print("dashboard_screenshot: Xvfb is not installed (apt-get install xvfb mesa-vulkan-drivers)", file=sys.stderr)
        return 2
    if not args.recording.is_file():
        print(f"dashboard_screenshot: no recording {args.recording}", file=sys.stderr)
        return 2
    w, h = args.size.split("x")
    display = _free_display()
    xvfb = subprocess.Popen(
        ["Xvfb", f":{display}", "-screen", "0", f"{int(w) * 2}x{int(h) * 2}x24", "-nolisten", "tcp"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        time.sleep(1.0)
        args.output.parent.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, DISPLAY=f":{display}", RERUN_APP_ONLY="true")
        env.pop("WAYLAND_DISPLAY", None)
        cmd = [rerun_executable(), str(args.recording), "--window-size", args.size, "--screenshot-to", str(args.output)]
        res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.timeout)
        if res.returncode != 0 or not args.output.is_file():
            tail = (res.stderr.strip().splitlines() or ["?"])[-1]
            print(f"dashboard_screenshot: the viewer failed (exit {res.returncode}): {tail}", file=sys.stderr)
            return 1
    finally:
        xvfb.terminate()
        xvfb.wait(timeout=10)
    print(f"dashboard_screenshot: wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
