"""By-hand check of `fusiondrive drive` in a real X window (not a CI test; docs/human_data.md).

Starts Xvfb, runs `fusiondrive drive` in it, sends real X key events with xdotool (XTEST, as a
keyboard would), dumps the screen with xwd in the middle of the drive, presses Esc, and writes the
window's pixels as a PNG. Needs `apt-get install xvfb xdotool x11-apps`.

    python benchmarks/drive_window_check.py --out /tmp/drive-check [--png docs/figures/drive_window.png]
"""

from __future__ import annotations

import argparse
import os
import shutil
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

DISPLAY = ":99"
SCREEN = (800, 800)


def xwd_to_rgb(data: bytes) -> np.ndarray:
    """A ZPixmap TrueColor XWD dump (24 or 32 bits per pixel) -> [H, W, 3] uint8."""
    header = struct.unpack(">25I", data[:100])
    header_size, pixmap_format, width, height = header[0], header[2], header[4], header[5]
    byte_order, bits_per_pixel, bytes_per_line = header[7], header[11], header[12]
    masks, ncolors = header[14:17], header[19]
    if pixmap_format != 2 or bits_per_pixel not in (24, 32):
        raise ValueError(f"unsupported XWD: format {pixmap_format}, {bits_per_pixel} bits per pixel")
    offset = header_size + ncolors * 12  # the colormap entries follow the header and window name
    rows = np.frombuffer(data[offset : offset + bytes_per_line * height], np.uint8).reshape(
        height, bytes_per_line
    )
    step = bits_per_pixel // 8
    pixel_bytes = rows[:, : width * step].reshape(height, width, step).astype(np.uint32)
    order = range(step) if byte_order == 0 else reversed(range(step))  # 0: least significant byte first
    pixels = sum(pixel_bytes[..., k] << (8 * shift) for k, shift in enumerate(order))
    channels = [(pixels & mask) >> ((mask & -mask).bit_length() - 1) for mask in masks]
    return np.stack(channels, axis=-1).astype(np.uint8)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="scratch directory (created; must not exist)")
    parser.add_argument("--png", type=Path, help="where to write the window screenshot")
    args = parser.parse_args()
    for tool in ("Xvfb", "xdotool", "xwd"):
        if shutil.which(tool) is None:
            sys.exit(f"{tool} is missing: apt-get install xvfb xdotool x11-apps")
    args.out.mkdir(parents=True)
    env = {**os.environ, "DISPLAY": DISPLAY, "SDL_AUDIODRIVER": "dummy"}
    env.pop("SDL_VIDEODRIVER", None)  # a real (X11) window, not SDL's dummy driver
    xvfb = subprocess.Popen(["Xvfb", DISPLAY, "-screen", "0", f"{SCREEN[0]}x{SCREEN[1]}x24"])
    try:
        time.sleep(2)
        drive = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "fusiondrive.cli",
                "drive",
                "--out",
                str(args.out / "data"),
                "--driver",
                "xvfb",
            ]
            + ["--episodes", "3", "--roads", "roundabout", "--seed", "1", "--density", "0.3"],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        time.sleep(10)  # the window opens, then the simulator starts

        def key(*words: str) -> None:
            subprocess.run(["xdotool", *words], env=env, check=True)

        key("keydown", "Up")
        time.sleep(2.4)
        key("keyup", "Up")
        time.sleep(2.0)
        dump = subprocess.run(["xwd", "-root", "-silent"], env=env, check=True, capture_output=True).stdout
        key("key", "Escape")
        output, _ = drive.communicate(timeout=60)
    finally:
        xvfb.terminate()
    print(output.strip())
    screen = xwd_to_rgb(dump)
    # SDL centres its window on the screen; the drive window is MAP_PX x (MAP_PX + HUD_PX).
    from fusiondrive.envs.manual import HUD_PX, MAP_PX

    width, height = MAP_PX, MAP_PX + HUD_PX
    left, top = (SCREEN[0] - width) // 2, (SCREEN[1] - height) // 2
    window = screen[top : top + height, left : left + width]
    if args.png is not None:
        from PIL import Image

        Image.fromarray(window).quantize(colors=64).save(args.png, optimize=True)
        print(f"wrote {args.png} ({args.png.stat().st_size} bytes)")
    return drive.returncode


if __name__ == "__main__":
    sys.exit(main())
