"""A page in headless Chromium (Debian's ``chromium`` package): the viewer's end-to-end test and
the README's screenshot load ``ovmap-view``'s page with it. WebGL runs on SwiftShader (software),
so no GPU or display is needed."""

from __future__ import annotations

import base64
import io
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
import urllib.parse
import urllib.request
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image

from ovmap.errors import InputError
from ovmap.utils.io import atomic_path

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_browser() -> str | None:
    """The path of a Chromium-family browser (``$OVMAP_CHROMIUM`` first), or None."""
    env = os.environ.get("OVMAP_CHROMIUM")
    if env:
        return env if Path(env).is_file() else shutil.which(env)
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    return None


class _Page:
    """One tab of a headless Chromium, driven over the DevTools protocol (a websocket)."""

    def __init__(self, ws_url: str):
        from websockets.sync.client import connect  # viser's dependency

        self.ws = connect(ws_url, max_size=None, open_timeout=30)
        self.next_id = 0

    def call(self, method: str, **params) -> dict:
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=60))
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise InputError(f"Chromium: {method} failed: {msg['error']}")
                return msg.get("result", {})

    def close(self) -> None:
        self.ws.close()


def _devtools_port(proc: subprocess.Popen, log: Path, timeout_s: float) -> int:
    """The DevTools port Chromium prints to its stderr (here a file, so it can never block)."""
    end = time.monotonic() + timeout_s
    text = ""
    while time.monotonic() < end:
        text = log.read_text(errors="replace")
        m = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", text)
        if m:
            return int(m.group(1))
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    raise InputError("Chromium did not start its DevTools endpoint: " + text[-800:])


def screenshot(
    url: str,
    out: str | Path,
    size: tuple[int, int] = (1280, 800),
    until: Callable[[np.ndarray], bool] | None = None,
    settle_s: float = 3.0,
    timeout_s: float = 90.0,
    browser: str | None = None,
) -> Path:
    """Loads ``url`` in headless Chromium and writes a PNG of the page.

    The page is shot repeatedly over the DevTools protocol until ``until(image)`` holds (the
    viewer's page connects by websocket and draws the cloud with WebGL, which takes a moment),
    or, without ``until``, ``settle_s`` seconds after loading.

    Args:
        url: the page.
        out: the PNG to write.
        size: viewport (width, height) in pixels.
        until: a test of the (H, W, 3) uint8 shot; the first shot that passes is kept.
        settle_s: without ``until``, seconds to wait after the load before the shot.
        timeout_s: how long to wait for ``until``.
        browser: the browser's path; None = ``find_browser()``.

    Raises:
        InputError: no browser, it failed, or ``until`` never held (the last shot is still
            written, for a look).
    """
    browser = browser or find_browser()
    if browser is None:
        raise InputError(
            "no Chromium here: scripts/setup.sh installs Debian's `chromium` package "
            "(apt-get install chromium), or set OVMAP_CHROMIUM to a browser's path"
        )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="ovmap-chromium-") as profile:
        cmd = [
            browser,
            "--headless",
            "--no-sandbox",  # root in containers; the page is our own, on localhost
            "--disable-dev-shm-usage",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--hide-scrollbars",
            "--remote-debugging-port=0",
            "--remote-allow-origins=*",
            f"--user-data-dir={profile}",
            f"--window-size={size[0]},{size[1]}",
            "about:blank",
        ]
        log = Path(profile) / "stderr.log"
        with open(log, "w") as err:
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
        try:
            port = _devtools_port(proc, log, 30.0)
            req = urllib.request.Request(
                f"http://127.0.0.1:{port}/json/new?{urllib.parse.quote(url, safe='')}",
                method="PUT",
            )
            with urllib.request.urlopen(req, timeout=30) as resp:
                target = json.loads(resp.read())
            page = _Page(target["webSocketDebuggerUrl"])
            try:
                page.call(
                    "Emulation.setDeviceMetricsOverride",
                    width=size[0], height=size[1], deviceScaleFactor=1, mobile=False,
                )  # fmt: skip
                start = time.monotonic()
                passed = False
                while True:
                    time.sleep(0.5)
                    shot = base64.b64decode(
                        page.call("Page.captureScreenshot", format="png")["data"]
                    )
                    waited = time.monotonic() - start
                    if until is None:
                        if waited >= settle_s:
                            passed = True
                            break
                        continue
                    image = np.asarray(Image.open(io.BytesIO(shot)).convert("RGB"))
                    if until(image):
                        passed = True
                        break
                    if waited > timeout_s:
                        break
            finally:
                page.close()
        finally:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
    with atomic_path(out) as tmp:
        tmp.write_bytes(shot)
    if not passed:
        raise InputError(
            f"the page at {url} never showed what was waited for in {timeout_s:.0f} s; last shot: {out}"
        )
    return out
