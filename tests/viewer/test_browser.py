"""The viewer in a real browser: headless Chromium (software WebGL) opens the page, the map is
drawn, and real mouse clicks switch to semantic colours, hide a class and, on a camera frustum,
move the view to that camera.

The scene is the test room corner: a red floor (class "floor", class colour green) and a blue
wall (class "wall", class colour light blue), seen from behind the cameras. Screenshots are
kept in the test's tmp folder (and copied to $SGTOOL_VIEWER_SHOTS when that is set).
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from sgtool.geometry.se3 import quaternion_to_matrix
from sgtool.run_folder import load_run
from sgtool.viewer.scene import c2w_to_wxyz_position, scene_from_run

from ..export.make_run import corner_run

pytest.importorskip("viser", reason="the viewer needs viser (pip install 'sgtool[viz]')")

from sgtool.viewer import browser  # noqa: E402
from sgtool.viewer.server import MapViewer  # noqa: E402

if browser.find_chromium() is None:
    pytest.skip("no chromium on PATH (scripts/system-deps.sh installs it)", allow_module_level=True)

pytestmark = pytest.mark.slow

WIDTH, HEIGHT = 900, 640


def _centre(img: np.ndarray, rect: tuple[int, int, int, int]) -> np.ndarray:
    """[h, w, 3] int: the middle third of the canvas in both directions."""
    x, y, w, h = rect
    return img[y + h // 3 : y + 2 * h // 3, x + w // 3 : x + 2 * w // 3].astype(int)


def _fractions(patch: np.ndarray) -> dict[str, float]:
    r, g, b = patch[..., 0], patch[..., 1], patch[..., 2]
    return {
        "drawn": float((np.abs(patch - 255).max(-1) > 40).mean()),  # not the white background
        "red": float(((r > g + 60) & (r > b + 60)).mean()),  # the floor's rgb (0.8, 0.2, 0.2)
        "green": float(((g > r + 40) & (g > b + 40)).mean()),  # the floor's class colour
    }


def _shot_until(page, rect, ok, what: str, timeout_s: float = 150.0, keep: Path | None = None):
    """Take screenshots until ``ok(fractions)``; returns (image, fractions)."""
    deadline = time.monotonic() + timeout_s
    while True:
        png = page.screenshot()
        img = browser.decode_png(png)
        fr = _fractions(_centre(img, rect))
        if ok(fr):
            if keep is not None:
                keep.write_bytes(png)
            return img, fr
        if time.monotonic() > deadline:
            (keep or Path("/dev/null")).write_bytes(png)
            pytest.fail(f"{what}: not seen in {timeout_s:.0f} s (centre of the canvas: {fr})")
        time.sleep(1.0)


def _frustum_points(camera, rect, c2w: np.ndarray, viewer) -> list[tuple[float, float]]:
    """Viewport pixels on the wireframe of the frustum drawn at ``c2w`` (the midpoints of its
    image-plane rectangle's edges, as viser builds it), seen by the browser's ``camera``."""
    fov, aspect = viewer.scene.fov_y, viewer.scene.aspect
    y = np.tan(fov / 2)
    x, z = y * aspect, 1.0
    vs = np.cbrt(x * y * z / 3.0)
    s = viewer._frustum_scale() * 1.3  # keyframes are drawn 1.3x larger
    x, y, z = x / vs * s, y / vs * s, z / vs * s
    local = np.array([[0, -y, z], [0, y, z], [-x, 0, z], [x, 0, z]])
    world = local @ c2w[:3, :3].T + c2w[:3, 3]
    r_wc = quaternion_to_matrix(torch.tensor(np.asarray(camera.wxyz))).numpy()
    pc = (world - camera.position) @ r_wc  # into the browser camera (OpenCV axes)
    rx, ry, w, h = rect
    f = (h / 2) / np.tan(camera.fov / 2)
    return [(rx + w / 2 + f * p[0] / p[2], ry + h / 2 + f * p[1] / p[2]) for p in pc if p[2] > 0]


def _checkbox_of(label: str) -> str:
    """JavaScript: the checkbox in the GUI row whose label text is ``label``."""
    return (
        "(() => { let p = [...document.querySelectorAll('*')].find(e => e.children.length === 0"
        f" && e.textContent.trim() === {label!r});"
        " while (p && !p.querySelector('input[type=checkbox]')) p = p.parentElement;"
        " return p && p.querySelector('input[type=checkbox]'); })()"
    )


def test_the_map_is_drawn_and_gui_clicks_change_it(tmp_path):
    run_dir, _ = corner_run(tmp_path / "run")
    scene = scene_from_run(load_run(run_dir))
    viewer = MapViewer(port=0)
    try:
        viewer.show(scene)
        with browser.HeadlessChromium(WIDTH, HEIGHT, timeout_s=120) as page:
            page.open(viewer.url)
            page.wait_for("document.querySelector('canvas') !== null", 120)
            page.wait_for("document.body.innerText.includes('Colour by')", 120)
            browser.dismiss_notifications(page)  # "Software WebGL rendering detected"
            rect = browser.canvas_rect(page)
            assert rect[2] >= WIDTH // 2 and rect[3] >= HEIGHT // 2
            assert viewer.num_clients() == 1

            # 1. the map is drawn: the floor's red Gaussians fill most of the centre
            _, rgb = _shot_until(
                page, rect, lambda f: f["drawn"] > 0.5 and f["red"] > 0.3, "the map in rgb",
                keep=tmp_path / "viewer_rgb.png",
            )  # fmt: skip
            assert rgb["green"] < 0.02

            # 2. a real click on the dropdown, then on "semantic classes"
            browser.click_element(
                page,
                "[...document.querySelectorAll('input')]"
                ".find(e => e.type === 'text' && e.value === 'colour')",
            )
            browser.click_element(page, browser.by_text("[role=option]", "semantic classes"))
            page.wait_for("[...document.querySelectorAll('input')]"
                          ".some(e => e.value === 'semantic classes')")  # fmt: skip
            assert viewer.color_mode == "semantic"  # the click reached the server's callback
            _, sem = _shot_until(
                page, rect, lambda f: f["green"] > 0.3 and f["red"] < 0.05,
                "the floor in its class colour", keep=tmp_path / "viewer_semantic.png",
            )  # fmt: skip
            assert sem["drawn"] > 0.5

            # 3. untick "floor": its Gaussians go, the centre turns mostly background
            browser.click_element(page, _checkbox_of("floor"))
            deadline = time.monotonic() + 30
            while viewer.class_visible.get(0, True) and time.monotonic() < deadline:
                time.sleep(0.2)
            assert viewer.class_visible == {0: False, 1: True}
            hidden, _ = _shot_until(
                page, rect, lambda f: f["green"] < 0.02, "the floor hidden",
                keep=tmp_path / "viewer_no_floor.png",
            )  # fmt: skip

            # 4. click the middle camera's frustum: the view moves to that camera
            client = next(iter(viewer.server.get_clients().values()))
            target = scene.trajectories[0].c2w[0]
            for xy in _frustum_points(client.camera, rect, target, viewer):
                page.click(*xy)
                time.sleep(1.0)
                if np.linalg.norm(client.camera.position - target[:3, 3]) < 1e-3:
                    break
            else:
                pytest.fail("no click on the frustum of camera 0 moved the view there")
            wxyz, _ = c2w_to_wxyz_position(target)
            assert abs(float(np.dot(client.camera.wxyz, wxyz))) == pytest.approx(1.0, abs=1e-4)
            deadline = time.monotonic() + 150
            while True:  # the picture changes: the wall now fills the top of the view
                png = page.screenshot()
                moved = np.abs(browser.decode_png(png).astype(int) - hidden).max(-1) > 40
                if moved.mean() > 0.05:
                    break
                assert time.monotonic() < deadline, f"the view did not change ({moved.mean()})"
                time.sleep(1.0)
            (tmp_path / "viewer_camera0.png").write_bytes(png)
    finally:
        viewer.stop()
        out = os.environ.get("SGTOOL_VIEWER_SHOTS")
        if out:
            Path(out).mkdir(parents=True, exist_ok=True)
            for png in tmp_path.glob("viewer_*.png"):
                shutil.copy(png, Path(out) / png.name)
