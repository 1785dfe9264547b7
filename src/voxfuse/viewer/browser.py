"""Headless Chromium on the viewer, for the browser test and the viewer benchmark.

Uses Debian's ``chromium`` (``/usr/bin/chromium``) through Playwright; nothing is downloaded.
:data:`FRAME_RECORDER` is a page script that logs every frame the page receives: viser's websocket
lives in a Web Worker that hands decoded message batches to the page, so the script wraps
``Worker`` and records, for each ``BackgroundImageMessage``, the arrival time
(``performance.now()``, ms) and the image's size read from its JPEG/PNG header. Those are the
frames that reached the browser.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

from ..errors import VoxfuseError

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
    "--disable-quic",
]

FRAME_RECORDER = r"""
(() => {
  window.__viewerFrames = [];
  function imageSize(b) {
    if (b.length > 24 && b[0] === 0x89 && b[1] === 0x50) {  // PNG: IHDR width, height (big endian)
      const v = new DataView(b.buffer, b.byteOffset, b.byteLength);
      return [v.getUint32(16), v.getUint32(20)];
    }
    let i = 2;  // JPEG: walk the markers to the start-of-frame (SOF0..SOF3)
    while (i + 9 < b.length && b[i] === 0xff) {
      const m = b[i + 1];
      if (m >= 0xc0 && m <= 0xc3) return [(b[i + 7] << 8) | b[i + 8], (b[i + 5] << 8) | b[i + 6]];
      i += 2 + ((b[i + 2] << 8) | b[i + 3]);
    }
    return [0, 0];
  }
  const NativeWorker = window.Worker;
  window.Worker = function (...args) {
    const worker = new NativeWorker(...args);
    worker.addEventListener("message", (event) => {
      const data = event.data;
      if (!data || data.type !== "message_batch") return;
      const t = performance.now();
      for (const m of data.messages) {
        if (m.type === "BackgroundImageMessage" && m.rgb_data) {
          const [w, h] = imageSize(m.rgb_data);
          window.__viewerFrames.push({t: t, w: w, h: h});
        }
      }
    });
    return worker;
  };
  window.Worker.prototype = NativeWorker.prototype;
})();
"""


def require_chromium() -> Path:
    """The system Chromium, or a clear error saying how to install it."""
    if not CHROMIUM.is_file():
        raise VoxfuseError(f"{CHROMIUM} not found: the viewer's browser test needs Debian's chromium: "
                           "apt-get install -y chromium (make install does it when it sets up a fresh machine)")
    return CHROMIUM


@contextlib.contextmanager
def open_viewer_page(url: str, width: int = 800, height: int = 600):
    """A Playwright page on ``url`` in headless Chromium, with :data:`FRAME_RECORDER` installed."""
    from playwright.sync_api import sync_playwright

    exe = require_chromium()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(exe), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.add_init_script(FRAME_RECORDER)
            page.goto(url)
            yield page
        finally:
            browser.close()


def received_frames(page) -> list[dict]:
    """Frames the page has received so far: ``{"t": ms, "w": px, "h": px}`` in arrival order."""
    return page.evaluate("window.__viewerFrames")


def drag(page, x0: float, y0: float, dx: float, dy: float, seconds: float, steps_per_s: int = 30) -> None:
    """Drag with the left mouse button from ``(x0, y0)`` by ``(dx, dy)`` pixels over ``seconds``
    (viser's orbit controls rotate the camera)."""
    n = max(int(seconds * steps_per_s), 1)
    page.mouse.move(x0, y0)
    page.mouse.down()
    for k in range(1, n + 1):
        page.mouse.move(x0 + dx * k / n, y0 + dy * k / n)
        page.wait_for_timeout(1000.0 / steps_per_s)
    page.mouse.up()
