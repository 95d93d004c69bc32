"""A headless Chromium page driven over the DevTools protocol (screenshots, clicks, JS).

Used by the viewer's browser test and to make the docs screenshot; nothing here is needed to
*run* the viewer. Chromium runs with software WebGL (SwiftShader), no network other than the
page asked for, and a throw-away profile; :meth:`HeadlessChromium.close` ends it and its
children.

    with HeadlessChromium(width=1000, height=700) as page:
        page.open("http://127.0.0.1:8080/")
        page.wait_for("document.querySelector('canvas') !== null")
        png = page.screenshot()   # PNG bytes
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "chrome")
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--disable-default-apps",
    "--mute-audio",
    "--hide-scrollbars",
)


def find_chromium() -> str | None:
    """Path of a Chromium / Chrome executable on PATH, or None."""
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


class BrowserError(RuntimeError):
    """Chromium did not start, or a DevTools command failed."""


class HeadlessChromium:
    """One headless Chromium with one page, controlled over the DevTools websocket.

    Args:
        width, height: the page's viewport in CSS pixels.
        executable: Chromium binary (default: :func:`find_chromium`).
        timeout_s: how long to wait for Chromium to start and for each command.
    """

    def __init__(
        self,
        width: int = 1000,
        height: int = 700,
        *,
        executable: str | None = None,
        timeout_s: float = 60.0,
    ) -> None:
        exe = executable or find_chromium()
        if exe is None:
            raise BrowserError("no chromium on PATH; install it (apt-get install chromium)")
        self.timeout_s = timeout_s
        self._profile = tempfile.mkdtemp(prefix="sgtool-chromium-")
        args = [
            exe,
            *CHROMIUM_FLAGS,
            f"--user-data-dir={self._profile}",
            f"--window-size={width},{height}",
            "--remote-debugging-address=127.0.0.1",
            "--remote-debugging-port=0",
            "about:blank",
        ]
        self._proc = subprocess.Popen(
            args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
        )
        self._ws = None
        self._next_id = 0
        try:
            self._connect(width, height)
        except BaseException:
            self.close()
            raise

    # lifecycle --------------------------------------------------------------------------------
    def _connect(self, width: int, height: int) -> None:
        from websockets.sync.client import connect

        port_file = Path(self._profile) / "DevToolsActivePort"
        deadline = time.monotonic() + self.timeout_s
        while not (port_file.is_file() and len(port_file.read_text().split()) >= 2):
            if self._proc.poll() is not None:
                raise BrowserError(f"chromium exited with code {self._proc.returncode}")
            if time.monotonic() > deadline:
                raise BrowserError("chromium did not open its DevTools port in time")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        targets = self._http_json(port, "/json/list")
        page = next(t for t in targets if t.get("type") == "page")
        self._ws = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=30)
        self.call("Page.enable")
        self.call("Runtime.enable")
        self.call(
            "Emulation.setDeviceMetricsOverride",
            width=width,
            height=height,
            deviceScaleFactor=1,
            mobile=False,
        )

    @staticmethod
    def _http_json(port: int, path: str) -> Any:
        import urllib.request

        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with opener.open(f"http://127.0.0.1:{port}{path}", timeout=10) as r:
            return json.loads(r.read())

    def close(self) -> None:
        """Close the DevTools connection, end Chromium (its whole process group), delete the
        profile."""
        if self._ws is not None:
            with contextlib.suppress(Exception):  # closing anyway
                self._ws.close()
            self._ws = None
        if self._proc.poll() is None:
            try:
                os.killpg(self._proc.pid, signal.SIGTERM)
                self._proc.wait(timeout=10)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self._proc.pid, signal.SIGKILL)
                self._proc.wait(timeout=10)
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> HeadlessChromium:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # DevTools ---------------------------------------------------------------------------------
    def call(self, method: str, **params: Any) -> dict:
        """Send one DevTools command and return its ``result`` (events in between are dropped)."""
        assert self._ws is not None
        self._next_id += 1
        mid = self._next_id
        self._ws.send(json.dumps({"id": mid, "method": method, "params": params}))
        deadline = time.monotonic() + self.timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BrowserError(f"DevTools {method}: no answer in {self.timeout_s:.0f} s")
            msg = json.loads(self._ws.recv(timeout=left))
            if msg.get("id") == mid:
                if "error" in msg:
                    raise BrowserError(f"DevTools {method}: {msg['error']}")
                return msg.get("result", {})

    def open(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (JSON-serialisable results)."""
        res = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in res:
            det = res["exceptionDetails"]
            what = det.get("exception", {}).get("description") or det.get("text")
            raise BrowserError(f"javascript failed: {what}")
        return res.get("result", {}).get("value")

    def wait_for(self, expression: str, timeout_s: float | None = None) -> None:
        """Poll until ``expression`` is truthy in the page."""
        deadline = time.monotonic() + (timeout_s or self.timeout_s)
        while True:
            try:
                if self.evaluate(expression):
                    return
            except BrowserError:
                pass
            if time.monotonic() > deadline:
                raise BrowserError(f"timed out waiting for: {expression}")
            time.sleep(0.25)

    def screenshot(self) -> bytes:
        """PNG bytes of the viewport."""
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def click(self, x: float, y: float) -> None:
        """A left click at viewport pixel (x, y)."""
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            extra = {"button": "left", "clickCount": 1} if kind != "mouseMoved" else {}
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, **extra)


# helpers for viser's page ----------------------------------------------------------------------
def decode_png(png: bytes):
    """[H, W, 3] uint8 RGB of PNG bytes."""
    import cv2
    import numpy as np

    bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise BrowserError("the screenshot is not a PNG")
    return np.ascontiguousarray(bgr[..., ::-1])


def element_centre(page: HeadlessChromium, js_element: str) -> tuple[float, float] | None:
    """Viewport centre (x, y) of the element the JavaScript expression ``js_element`` gives, or
    None when it is absent or not laid out."""
    rect = page.evaluate(
        f"(() => {{ const e = {js_element}; if (!e) return null;"
        " const r = e.getBoundingClientRect();"
        " return r.width > 0 ? [r.x + r.width / 2, r.y + r.height / 2] : null; })()"
    )
    return None if rect is None else (float(rect[0]), float(rect[1]))


def by_text(selector: str, text: str) -> str:
    """JavaScript for the first ``selector`` element whose trimmed text is ``text``."""
    return (
        f"[...document.querySelectorAll({json.dumps(selector)})]"
        f".find(e => e.textContent.trim() === {json.dumps(text)})"
    )


def click_element(page: HeadlessChromium, js_element: str, timeout_s: float = 30.0) -> None:
    """Wait for the element to be laid out, then click its centre with the mouse."""
    deadline = time.monotonic() + timeout_s
    while (xy := element_centre(page, js_element)) is None:
        if time.monotonic() > deadline:
            raise BrowserError(f"no element to click: {js_element}")
        time.sleep(0.25)
    page.click(*xy)


def canvas_rect(page: HeadlessChromium) -> tuple[int, int, int, int]:
    """(x, y, width, height) in viewport pixels of the viewer's largest canvas (the 3D view)."""
    r = page.evaluate(
        "(() => { const cs = [...document.querySelectorAll('canvas')]"
        ".map(c => c.getBoundingClientRect()).filter(r => r.width > 0)"
        ".sort((a, b) => b.width * b.height - a.width * a.height);"
        " return cs.length ? [cs[0].x, cs[0].y, cs[0].width, cs[0].height] : null; })()"
    )
    if r is None:
        raise BrowserError("the page has no visible canvas")
    return tuple(int(round(v)) for v in r)  # type: ignore[return-value]


def dismiss_notifications(page: HeadlessChromium) -> int:
    """Click the close button of every Mantine notification (e.g. "Software WebGL rendering
    detected"); returns how many were closed."""
    n = 0
    for _ in range(5):
        xy = element_centre(
            page,
            "[...document.querySelectorAll('.mantine-Notification-root, [class*=Notification]')]"
            ".map(e => e.querySelector('button')).find(b => b && b.getBoundingClientRect().width)",
        )
        if xy is None:
            break
        page.click(*xy)
        n += 1
        time.sleep(0.5)
    return n
