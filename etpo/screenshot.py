"""``etpo screenshot``: render a dashboard recording to a PNG with the native Rerun viewer under Xvfb.

The docs' picture (``docs/img/dashboard.png``, docs/dashboard.md) is made this way. It needs ``Xvfb``
and a Vulkan driver (Debian: ``apt-get install xvfb mesa-vulkan-drivers``; the viewer then renders
on the CPU with lavapipe). The viewer opens the recording with the blueprint the services sent,
lays it out, saves the PNG and quits.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
from pathlib import Path

from etpo.shared.errors import EtpoError, InputError

__all__ = ["DESCRIPTION", "add_arguments", "run"]

DESCRIPTION = (
    "Render a dashboard recording (.rrd) to a PNG with the native Rerun viewer under a virtual X display "
    "(needs Xvfb and a Vulkan driver: apt-get install xvfb mesa-vulkan-drivers)."
)
_SIZE = re.compile(r"^([1-9][0-9]{1,4})x([1-9][0-9]{1,4})$")
_XVFB_START = 1.0  # seconds Xvfb gets to open its display before the viewer connects


class ScreenshotError(EtpoError):
    """Xvfb or the viewer is missing or failed; the message names which."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", type=Path, help="the .rrd file (e.g. from etpo demo --rerun save FILE)")
    p.add_argument("output", type=Path, help="the PNG to write")
    p.add_argument("--size", default="1600x1000", help="window size in logical points, WxH (default 1600x1000)")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds to wait for the viewer (default 300)")


def _free_display() -> int:
    for n in range(90, 200):
        if not Path(f"/tmp/.X11-unix/X{n}").exists() and not Path(f"/tmp/.X{n}-lock").exists():
            return n
    raise ScreenshotError("no free X display number between :90 and :199")


def run(args: argparse.Namespace) -> int:
    m = _SIZE.match(args.size)
    if m is None:
        raise InputError(f"--size {args.size!r}: expected WxH in points, e.g. 1600x1000")
    if not args.timeout > 0:
        raise InputError(f"--timeout {args.timeout:g}: must be positive")
    if not args.recording.is_file():
        raise InputError(f"no recording {str(args.recording)!r}")
    if not args.output.parent.is_dir():
        raise InputError(f"output {str(args.output)!r}: directory {str(args.output.parent)!r} does not exist")
    if shutil.which("Xvfb") is None:
        raise ScreenshotError("Xvfb is not installed (apt-get install xvfb mesa-vulkan-drivers)")
    from etpo.shared.rerun_process import rerun_executable

    w, h = int(m.group(1)), int(m.group(2))
    display = _free_display()
    xvfb = subprocess.Popen(
        ["Xvfb", f":{display}", "-screen", "0", f"{w * 2}x{h * 2}x24", "-nolisten", "tcp"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        try:
            xvfb.wait(timeout=_XVFB_START)
            raise ScreenshotError(f"Xvfb exited with code {xvfb.returncode} on display :{display}")
        except subprocess.TimeoutExpired:
            pass  # still running: the display is up
        env = dict(os.environ, DISPLAY=f":{display}", RERUN_APP_ONLY="true")
        env.pop("WAYLAND_DISPLAY", None)
        cmd = [rerun_executable(), str(args.recording), "--window-size", args.size, "--screenshot-to", str(args.output)]
        try:
            res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.timeout)
        except subprocess.TimeoutExpired:
            raise ScreenshotError(f"the viewer did not finish within {args.timeout:g} s") from None
        if res.returncode != 0 or not args.output.is_file():
            tail = (res.stderr.strip().splitlines() or ["?"])[-1]
            raise ScreenshotError(f"the viewer failed (exit {res.returncode}): {tail}")
    finally:
        if xvfb.poll() is None:
            xvfb.terminate()
            xvfb.wait(timeout=10)
    print(f"etpo screenshot: wrote {args.output}")
    return 0
