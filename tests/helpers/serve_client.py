"""Talking to a real nerdf-serve: ``Server`` runs ``python -m nerdf.runtime.serve`` (as the
console script would) on a free loopback port and sends it requests; request bodies, the error
text of a response, and scripts/serve_load.py (the load generator) loaded as a module."""

from __future__ import annotations

import http.client
import importlib.util
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from helpers.tiny_model import orbit_c2ws

SERVE_CMD = [sys.executable, "-m", "nerdf.runtime.serve"]
START_TIMEOUT_S = 60.0


class Server:
    """A nerdf-serve subprocess; stderr is collected by a thread (the pipe never fills)."""

    def __init__(self, model_path: Path, *args: str) -> None:
        self.proc = subprocess.Popen([*SERVE_CMD, str(model_path), "--port", "0", *args],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._port: list[int] = []
        self._ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()
        if not self._ready.wait(START_TIMEOUT_S) or not self._port:
            self.proc.kill()
            raise AssertionError(f"nerdf-serve did not start: {self.lines}")
        self.port = self._port[0]

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))
            if " on http://127.0.0.1:" in line and not self._port:
                self._port.append(int(line.rsplit(":", 1)[1]))
                self._ready.set()
        self._ready.set()

    def request(self, method: str, path: str, body: bytes | str | None = None,
                headers: dict | None = None, timeout: float = 60.0):
        """-> (status, headers with lower-case names, body bytes)."""
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=timeout)
        try:
            if isinstance(body, str):
                body = body.encode()
            conn.request(method, path, body=body, headers=headers or {})
            resp = conn.getresponse()
            return resp.status, {k.lower(): v for k, v in resp.getheaders()}, resp.read()
        finally:
            conn.close()

    def render(self, camera: dict, fmt: str | None = None):
        path = "/render" if fmt is None else f"/render?format={fmt}"
        return self.request("POST", path, json.dumps(camera))

    def peak_rss_mb(self) -> float:
        """VmHWM of the server process (Linux), in MiB."""
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
        return float("nan")

    def wait_for_line(self, text: str, timeout: float = 10.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(text in line for line in self.lines):
                return True
            time.sleep(0.05)
        return False

    def stop(self, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"nerdf-serve ignored SIGTERM: {self.lines[-5:]}") from None


def request_cameras(n: int = 4) -> list[dict]:
    """n distinct request bodies: training-orbit poses, some with their own sizes."""
    c2ws = orbit_c2ws()
    out = []
    for k in range(n):
        cam = {"camera_to_world": c2ws[(3 * k) % len(c2ws)].tolist()}
        if k % 2:
            cam.update(width=40, height=24, fov_y=50.0)
        out.append(cam)
    return out


def error_message(body: bytes) -> str:
    doc = json.loads(body)
    assert set(doc) == {"error"}, doc
    return doc["error"]


def big_frame(side: int) -> dict:
    """A square frame with the default camera's pose and field of view."""
    return {"width": side, "height": side}


def load_serve_load():
    """scripts/serve_load.py as a module (the load generator the benchmark command runs)."""
    path = Path(__file__).resolve().parents[2] / "scripts" / "serve_load.py"
    spec = importlib.util.spec_from_file_location("serve_load", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("serve_load", module)  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module
