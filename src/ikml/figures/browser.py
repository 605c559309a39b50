"""Headless Chromium screenshots of a local page, over the DevTools protocol.

``chromium --headless --screenshot`` shoots at the load event, before a websocket client such as
viser's has received its scene; here the page is opened, the shot waits until the page shows a
given text and its WebGL canvas has had time to draw (software rendering through SwiftShader:
without it the canvas stays blank on a machine without a GPU). Only loopback addresses are
used: the browser's DevTools endpoint binds 127.0.0.1.
"""

from __future__ import annotations

import asyncio
import base64
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from ikml.extras import require

__all__ = ["chromium_path", "screenshot"]

_BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
# viser shows a notification that WebGL runs in software; it would cover part of the scene
_HIDE_NOTIFICATIONS = (
    "document.querySelectorAll('[role=alert]').forEach(e => {"
    " const box = e.closest('.mantine-Notification-root') || e; box.style.display = 'none'; });"
)


def chromium_path() -> str | None:
    """The Chromium (or Chrome) executable on PATH, or None."""
    for name in _BROWSERS:
        found = shutil.which(name)
        if found:
            return found
    return None


def screenshot(
    url: str,
    path: str | Path,
    *,
    size: tuple[int, int] = (1200, 800),
    wait_text: str | None = None,
    settle_s: float = 4.0,
    timeout_s: float = 60.0,
    hide_notifications: bool = True,
) -> Path:
    """Open ``url`` in headless Chromium and save a PNG of the viewport.

    Args:
        url: the page (a loopback address).
        path: where the PNG goes.
        size: viewport (width, height) [px].
        wait_text: wait until the page's text contains this (e.g. a GUI label), then settle.
        settle_s: extra wait for the WebGL scene to draw [s].
        timeout_s: give up after this long [s] (TimeoutError).
        hide_notifications: hide toast notifications before the shot.

    Returns:
        ``path``.
    """
    websockets = require("websockets", "view", "ikml.figures.browser.screenshot")
    exe = chromium_path()
    if exe is None:
        raise FileNotFoundError(
            "no Chromium on PATH: apt-get install chromium (Debian) or install Google Chrome"
        )
    path = Path(path)
    profile = tempfile.mkdtemp(prefix="ikml-chromium-")
    width, height = size
    proc = subprocess.Popen(
        [
            exe,
            "--headless",
            "--no-sandbox",
            "--use-gl=swiftshader",
            "--enable-unsafe-swiftshader",
            "--remote-debugging-address=127.0.0.1",
            "--remote-debugging-port=0",
            "--no-first-run",
            "--no-default-browser-check",
            f"--user-data-dir={profile}",
            f"--window-size={width},{height}",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        ws_url = _devtools_url(proc, timeout_s)
        png = asyncio.run(
            _shoot(
                websockets,
                ws_url,
                url,
                width,
                height,
                wait_text,
                settle_s,
                timeout_s,
                hide_notifications,
            )
        )
        path.parent.mkdir(parents=True, exist_ok=True)
        from ikml.files import atomic_path

        with atomic_path(path) as tmp:
            tmp.write_bytes(png)
        return path
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        shutil.rmtree(profile, ignore_errors=True)


def _devtools_url(proc: subprocess.Popen, timeout_s: float) -> str:
    assert proc.stderr is not None
    deadline = time.monotonic() + timeout_s
    lines = []
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if "DevTools listening on" in line:
            return line.split("listening on", 1)[1].strip()
    raise RuntimeError("Chromium did not start its DevTools endpoint:\n" + "".join(lines[-20:]))


async def _shoot(
    websockets, ws_url, url, width, height, wait_text, settle_s, timeout_s, hide_notifications
) -> bytes:
    deadline = time.monotonic() + timeout_s
    async with websockets.connect(ws_url, max_size=1 << 27) as ws:
        counter = 0

        async def call(method: str, params: dict | None = None, session: str | None = None):
            nonlocal counter
            counter += 1
            msg: dict = {"id": counter, "method": method, "params": params or {}}
            if session:
                msg["sessionId"] = session
            await ws.send(json.dumps(msg))
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"Chromium did not answer {method} in time")
                reply = json.loads(await asyncio.wait_for(ws.recv(), left))
                if reply.get("id") == counter:
                    if "error" in reply:
                        raise RuntimeError(f"Chromium {method}: {reply['error']}")
                    return reply.get("result", {})

        target = await call("Target.createTarget", {"url": "about:blank"})
        session = (
            await call("Target.attachToTarget", {"targetId": target["targetId"], "flatten": True})
        )["sessionId"]
        await call(
            "Emulation.setDeviceMetricsOverride",
            {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False},
            session,
        )
        await call("Page.navigate", {"url": url}, session)
        if wait_text:
            while True:
                res = await call(
                    "Runtime.evaluate",
                    {
                        "expression": "document.body ? document.body.innerText : ''",
                        "returnByValue": True,
                    },
                    session,
                )
                if wait_text in str(res.get("result", {}).get("value", "")):
                    break
                if time.monotonic() > deadline:
                    raise TimeoutError(f"the page never showed {wait_text!r}")
                await asyncio.sleep(0.25)
        await asyncio.sleep(settle_s)
        if hide_notifications:
            await call("Runtime.evaluate", {"expression": _HIDE_NOTIFICATIONS}, session)
            await asyncio.sleep(0.5)
        shot = await call("Page.captureScreenshot", {"format": "png"}, session)
        return base64.b64decode(shot["data"])
