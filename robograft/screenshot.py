"""A picture of a run as the Rerun viewer shows it, taken without a screen.

  python -m robograft.screenshot recordings/<run>/nao.rrd -o docs/figures/rerun-nao.png

Starts a virtual X display (`Xvfb -extension Composite`, the viewer does not draw with the
extension on), opens the run's .rrd in the Rerun viewer of the installed rerun-sdk there
(software Vulkan: Mesa's lavapipe), waits until the window has settled (the blueprint the
recording carries opens at the run's last tick), grabs the display and stops both.

Needs the Debian packages `xvfb` and `mesa-vulkan-drivers` (`apt-get install xvfb
mesa-vulkan-drivers`); without them it says which is missing and exits 2.
"""
from __future__ import annotations

import argparse
import glob
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from robograft.supervisor import stop_group

VULKAN_ICDS = "/usr/share/vulkan/icd.d/lvp_icd.*.json"  # Mesa's software Vulkan (lavapipe)


class Unavailable(RuntimeError):
    """What this machine lacks to take the picture, in words."""


def missing() -> str | None:
    """Why a screenshot cannot be taken here, or None if it can."""
    need = []
    if shutil.which("Xvfb") is None:
        need.append("Xvfb (Debian package xvfb)")
    if not glob.glob(VULKAN_ICDS):
        need.append("a software Vulkan driver (Debian package mesa-vulkan-drivers)")
    try:
        from PIL import ImageGrab, features
        if not features.check("xcb"):
            need.append("Pillow built with XCB (to grab the display)")
        del ImageGrab
    except ImportError:
        need.append("Pillow")
    return ("missing: " + "; ".join(need)) if need else None


def _start_xvfb(size: tuple[int, int]) -> tuple[subprocess.Popen, str]:
    r, w = os.pipe()
    try:
        # -displayfd: Xvfb picks a free display number and writes it here once it is ready.
        # -dpi 96: a screen with a size in mm, so the viewer takes 1 pixel per point (without it
        # it guessed 2 on a large screen).
        x = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-screen", "0", f"{size[0]}x{size[1]}x24",
                              "-extension", "Composite", "-dpi", "96", "-nolisten", "tcp"], pass_fds=(w,),
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    finally:
        os.close(w)
    with os.fdopen(r) as f:
        num = f.readline().strip()
    if not num:
        err = x.stderr.read().decode(errors="replace")[-500:] if x.poll() is not None else ""
        stop_group(x)
        raise Unavailable(f"Xvfb did not start: {err or 'no display number'}")
    return x, f":{num}"


def _changed(a, b) -> float:
    """Share of pixels that differ between two grabs."""
    import numpy as np
    x, y = np.asarray(a), np.asarray(b)
    return float((x != y).any(axis=-1).mean())


def blank(img) -> bool:
    """A picture with (almost) nothing on it: one colour, or nearly."""
    import numpy as np
    a = np.asarray(img.convert("RGB")).reshape(-1, 3)
    return a.std(axis=0).max() < 8 or len(np.unique(a[::37], axis=0)) < 16


WINDOW = (1600, 1000)  # the viewer's window, in pixels (points, at the 96 dpi of the virtual screen)
NOTICES_S = 10.0  # the viewer's start-up notices (software renderer, container) stay this long


def screenshot(rrd: str | Path, out: str | Path, timeout: float = 120.0, settle: float = 2.0, log=None) -> Path:
    """Open `rrd` in the viewer on a virtual display and save what it shows to `out` (PNG):
    once the window has drawn something, its notices are gone (NOTICES_S) and nothing but
    the FPS counter has changed for `settle` seconds."""
    from PIL import ImageGrab

    from robograft.rrd import rerun_binary
    rrd, out = Path(rrd), Path(out)
    if not rrd.exists():
        raise FileNotFoundError(f"no recording {rrd}")
    why = missing()
    if why:
        raise Unavailable(why)
    xvfb = viewer = None
    with tempfile.TemporaryDirectory(prefix="rg-xdg-") as xdg:
        os.chmod(xdg, 0o700)
        try:
            # No window manager: the window keeps its own size at the top left; only it is grabbed.
            # Twice the window's width: the pointer starts at the screen's centre, off the window
            # (over a plot it would open a tooltip).
            xvfb, display = _start_xvfb((2 * WINDOW[0] + 64, WINDOW[1] + 64))
            env = {k: v for k, v in os.environ.items() if k not in ("WAYLAND_DISPLAY",)}
            # A home of its own: the viewer restores its window (size, layout) from its app
            # state, and the user's must not change the picture nor be changed by it.
            env.update(DISPLAY=display, XDG_RUNTIME_DIR=xdg, HOME=xdg, XDG_DATA_HOME=f"{xdg}/data",
                       XDG_CONFIG_HOME=f"{xdg}/config", XDG_CACHE_HOME=f"{xdg}/cache")
            viewer_log = open(Path(xdg) / "viewer.log", "wb")
            # Its own server on a free loopback port: a viewer already running elsewhere is never
            # handed the file.
            viewer = subprocess.Popen([rerun_binary(), str(rrd.resolve()), "--window-size", f"{WINDOW[0]}x{WINDOW[1]}",
                                       "--port", "auto", "--bind", "127.0.0.1", "--hide-welcome-screen"],
                                      env=env, stdout=viewer_log, stderr=subprocess.STDOUT, start_new_session=True)
            t_end = time.monotonic() + timeout
            prev, still_since, shot, first = None, None, None, None
            while time.monotonic() < t_end:
                time.sleep(0.5)
                if viewer.poll() is not None:
                    viewer_log.flush()
                    raise Unavailable(f"the viewer exited with code {viewer.returncode}: "
                                      f"{(Path(xdg) / 'viewer.log').read_text(errors='replace')[-800:]}")
                img = ImageGrab.grab(bbox=(0, 0, *WINDOW), xdisplay=display)
                if blank(img):
                    prev, still_since = None, None
                    continue
                first = first or time.monotonic()
                # Settled: no more than 0.1 % of the pixels changed (the FPS counter) for `settle` s:
                # loading indicators and the viewer's start-up notices are gone by then.
                if prev is not None and _changed(prev, img) <= 0.001:
                    still_since = still_since or time.monotonic()
                    if time.monotonic() - still_since >= settle and time.monotonic() - first >= NOTICES_S:
                        shot = img
                        break
                else:
                    still_since = None
                prev = img
            if shot is None:
                if prev is None:
                    raise Unavailable(f"the viewer showed nothing within {timeout:.0f} s")
                shot = prev  # still moving (a live counter): the newest grab
                if log:
                    log(f"the viewer did not settle within {timeout:.0f} s; saving the last picture")
            out.parent.mkdir(parents=True, exist_ok=True)
            shot.save(out)
            return out
        finally:
            stop_group(viewer)
            stop_group(xvfb)
            if viewer is not None:
                viewer_log.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m robograft.screenshot", description=__doc__.split("\n")[0])
    p.add_argument("rrd", help="a run's .rrd (recordings/<run>/<robot>.rrd)")
    p.add_argument("-o", "--out", required=True, help="the PNG to write")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the viewer (default 120)")
    a = p.parse_args(argv)
    try:
        path = screenshot(a.rrd, a.out, a.timeout, log=lambda m: print(m, file=sys.stderr))
    except (Unavailable, FileNotFoundError) as e:
        print(f"screenshot: {e}", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
