"""Screenshots of `sgtool view RUN` in headless Chromium (the pictures in docs/viewer.md).

    python scripts/viewer_screenshot.py RUN OUT_DIR [--size 1200x760] [--eye X,Y,Z --look-at X,Y,Z]

Writes OUT_DIR/viewer_rgb.png and OUT_DIR/viewer_semantic.png (the second after a real click
on the colour dropdown). Needs viser and chromium, like tests/viewer/test_browser.py.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from sgtool.run_folder import load_run
from sgtool.viewer import browser
from sgtool.viewer.scene import scene_from_run
from sgtool.viewer.server import MapViewer


def _settled(page, rect, settle_s: float, timeout_s: float) -> bytes:
    """Screenshot once two in a row ``settle_s`` apart agree (the splats have faded in)."""
    x, y, w, h = rect
    prev = None
    deadline = time.monotonic() + timeout_s
    while True:
        png = page.screenshot()
        img = browser.decode_png(png)[y : y + h, x : x + w].astype(np.int16)
        if prev is not None and np.abs(img - prev).mean() < 0.5:
            return png
        if time.monotonic() > deadline:
            return png
        prev = img
        time.sleep(settle_s)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--size", default="1200x760")
    ap.add_argument("--eye", help="initial camera position X,Y,Z (world metres)")
    ap.add_argument("--look-at", help="initial camera target X,Y,Z (world metres)")
    ap.add_argument("--max-frustums", type=int, default=30)
    args = ap.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    scene = scene_from_run(load_run(args.run))
    viewer = MapViewer(port=0, max_frustums=args.max_frustums, title=f"sgtool: {args.run.name}")
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        viewer.show(scene)
        url = viewer.url
        params = []
        if args.eye:
            params.append(f"initialCameraPosition={args.eye}")
        if args.look_at:
            params.append(f"initialCameraLookAt={args.look_at}")
        if params:
            url += "?" + "&".join(params)
        with browser.HeadlessChromium(width, height, timeout_s=180) as page:
            page.open(url)
            page.wait_for("document.body.innerText.includes('Colour by')", 180)
            browser.dismiss_notifications(page)
            rect = browser.canvas_rect(page)
            (args.out / "viewer_rgb.png").write_bytes(_settled(page, rect, 3.0, 180))
            browser.click_element(
                page,
                "[...document.querySelectorAll('input')]"
                ".find(e => e.type === 'text' && e.value === 'colour')",
            )
            browser.click_element(page, browser.by_text("[role=option]", "semantic classes"))
            page.call("Input.dispatchMouseEvent", type="mouseMoved", x=5, y=height - 5)
            (args.out / "viewer_semantic.png").write_bytes(_settled(page, rect, 3.0, 180))
    finally:
        viewer.stop()
    print(f"wrote {args.out / 'viewer_rgb.png'} and {args.out / 'viewer_semantic.png'}")


if __name__ == "__main__":
    main()
