"""A small headless-Chromium driver over W3C WebDriver (chromedriver), standard library only.

    with Chromium(width=640, height=480) as browser:
        browser.goto("http://127.0.0.1:8000/")
        browser.wait_for("return window.nerdfViewer && window.nerdfViewer.ready")
        png = browser.screenshot()

chromedriver speaks WebDriver as JSON over HTTP, so urllib is the whole client: start
chromedriver on a free loopback port, open a session with a fresh profile folder, navigate,
run scripts, take screenshots, close. Used by the browser benchmark (bench/browser_fps.py) and
the viewer's tests (tests/helpers/browser.py). Debian's packages: chromium, chromium-driver.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import socket
import subprocess
import tempfile
import time
import urllib.error
import urllib.request
from typing import Any

# Flags for a quiet, reproducible headless browser: no GPU (a CI machine has none), no network
# of its own (updates, sync, first-run pages), no sandbox (containers run it as root).
CHROMIUM_ARGS = ("--headless=new", "--no-sandbox", "--disable-gpu",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--no-first-run", "--disable-dev-shm-usage")
START_TIMEOUT_S = 30.0


class BrowserError(RuntimeError):
    """chromedriver or the browser failed; the message says which command and why."""


def find_chromium() -> tuple[str, str] | None:
    """(chromium, chromedriver) executables, or None when either is missing. $NERDF_CHROMIUM and
    $NERDF_CHROMEDRIVER override the search (chromium / chromium-browser / google-chrome)."""
    browser = os.environ.get("NERDF_CHROMIUM") or next(
        (p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p),
        None)
    driver = os.environ.get("NERDF_CHROMEDRIVER") or shutil.which("chromedriver")
    return (browser, driver) if browser and driver else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Chromium:
    """One headless Chromium session; a context manager (close() ends the browser and driver)."""

    def __init__(self, width: int = 800, height: int = 600, extra_args: tuple[str, ...] = ()):
        found = find_chromium()
        if found is None:
            raise BrowserError("chromium and chromedriver are needed (apt install chromium "
                               "chromium-driver)")
        self.binary, driver = found
        self.port = _free_port()
        self.profile = tempfile.mkdtemp(prefix="nerdf-chromium-")
        self.driver = subprocess.Popen([driver, f"--port={self.port}"], stdout=subprocess.DEVNULL,
                                       stderr=subprocess.DEVNULL)
        self.session: str | None = None
        try:
            self._wait_ready()
            args = [*CHROMIUM_ARGS, f"--user-data-dir={self.profile}",
                    f"--window-size={width},{height}", *extra_args]
            value = self._call("POST", "/session", {"capabilities": {"alwaysMatch": {
                "browserName": "chrome",
                "goog:chromeOptions": {"binary": self.binary, "args": args}}}})
            self.session = value["sessionId"]
            self.version = value.get("capabilities", {}).get("browserVersion", "unknown")
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------------ protocol

    def _call(self, method: str, path: str, body: Any = None, timeout: float = 120.0) -> Any:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(f"http://127.0.0.1:{self.port}{path}", data=data,
                                     method=method,
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=timeout) as resp:
                answer = json.loads(resp.read() or b"{}")
        except urllib.error.HTTPError as err:
            try:
                value = json.loads(err.read()).get("value", {})
                text = f"{value.get('error')}: {str(value.get('message', ''))[:500]}"
            except (ValueError, AttributeError):
                text = str(err)
            raise BrowserError(f"WebDriver {method} {path}: {text}") from None
        except (urllib.error.URLError, OSError) as err:
            raise BrowserError(f"WebDriver {method} {path}: {err}") from None
        return answer.get("value")

    def _wait_ready(self) -> None:
        end = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < end:
            if self.driver.poll() is not None:
                raise BrowserError(f"chromedriver exited with status {self.driver.returncode}")
            try:
                if (self._call("GET", "/status", timeout=2.0) or {}).get("ready"):
                    return
            except BrowserError:
                pass
            time.sleep(0.1)
        raise BrowserError(f"chromedriver did not answer within {START_TIMEOUT_S:g} s")

    def _session(self, path: str) -> str:
        return f"/session/{self.session}{path}"

    # ------------------------------------------------------------------------ commands

    def goto(self, url: str) -> None:
        self._call("POST", self._session("/url"), {"url": url})

    def execute(self, script: str, *args: Any) -> Any:
        """Run a function body in the page (``return ...`` gives the value); a returned Promise is
        awaited by the driver (up to the script timeout)."""
        return self._call("POST", self._session("/execute/sync"), {"script": script,
                                                                    "args": list(args)})

    def set_script_timeout(self, seconds: float) -> None:
        self._call("POST", self._session("/timeouts"), {"script": int(seconds * 1000)})

    def wait_for(self, script: str, timeout: float = 30.0, interval: float = 0.1) -> Any:
        """Poll ``script`` until it returns something truthy; BrowserError past ``timeout``."""
        end = time.monotonic() + timeout
        while True:
            value = self.execute(script)
            if value:
                return value
            if time.monotonic() > end:
                raise BrowserError(f"timed out after {timeout:g} s waiting for: {script[:120]}")
            time.sleep(interval)

    def screenshot(self) -> bytes:
        """The viewport as PNG bytes."""
        return base64.b64decode(self._call("GET", self._session("/screenshot")))

    def console_log(self) -> list[dict]:
        """Browser log entries (chromedriver's legacy log endpoint; [] where unsupported)."""
        try:
            return self._call("POST", self._session("/se/log"), {"type": "browser"}) or []
        except BrowserError:
            return []

    def close(self) -> None:
        if self.session is not None:
            try:
                self._call("DELETE", self._session(""), timeout=30.0)
            except BrowserError:
                pass
            self.session = None
        if self.driver.poll() is None:
            self.driver.terminate()
            try:
                self.driver.wait(10)
            except subprocess.TimeoutExpired:
                self.driver.kill()
                self.driver.wait()
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> "Chromium":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# The canvas of the viewer page as base64 RGBA, with its size (read back by the tests and the
# benchmark). String.fromCharCode over slices: one call over a whole frame overflows the stack.
CANVAS_PIXELS_JS = """
const c = document.getElementById(arguments[0] || 'view');
const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
let s = '';
for (let i = 0; i < d.length; i += 0x8000) s += String.fromCharCode.apply(null, d.subarray(i, i + 0x8000));
return [c.width, c.height, btoa(s)];
"""


def canvas_rgb(browser: Chromium, canvas_id: str = "view"):
    """The page's canvas as uint8 [H, W, 3] (numpy)."""
    import numpy as np

    w, h, data = browser.execute(CANVAS_PIXELS_JS, canvas_id)
    rgba = np.frombuffer(base64.b64decode(data), np.uint8).reshape(h, w, 4)
    return rgba[..., :3].copy()
