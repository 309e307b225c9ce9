#!/usr/bin/env python
"""Load a running nerdf-serve over loopback and report status counts, latency and server memory.

    python scripts/serve_load.py [--model scene.onnx] [--requests 1000] [--concurrency 8]
                                 [--max-concurrency 2] [--queue-timeout 10]
                                 [--hostile [--idle 2000] [--slow 50]]

Without --model a tiny random-weight student is exported to a temporary folder first (needs the
[train] extra: torch). The script starts ``python -m nerdf.runtime.serve MODEL --port 0`` itself,
sends the requests from --concurrency client threads (one connection per request, as the server
closes each), and prints one JSON line: requests, concurrency, statuses, count of 5xx, latency
p50 / p90 / p99 / max in ms (client side: connect to last byte), requests/s, and the server's
peak resident memory (VmHWM from /proc) plus its resident memory after warm-up and at the end.

--hostile: the floods (hostile_figures), then under "fairness" (fairness_figures, a server with
the default 2 slots and 8-deep queue): 12 client threads from 127.0.0.2 sending 640x480 renders
back to back while 10 small 48x32 renders come one after another from 127.0.0.1 (per-address
answer counts, the small ones' p50 / p99 latency), and a 200 kB request line from a plain socket
(the status it reads: 414, or the socket error where the server resets it).

One request in ten is a malformed one (bad JSON, a negative focal length, a frame over the size
limit, an unknown endpoint) whose 4xx answer is checked too: a server under load must keep
telling bad requests from good ones. tests/test_serve.py runs this with 1,000 requests at 8
concurrent and asserts zero 5xx; BENCHMARKS.md ("Issue 7: reliability") records the figures.

Why the server's default two render slots with a 10 s queue timeout: 8 clients on 2 slots means
a request waits behind at most 3 others (tens of ms on an idle machine), and 10 s keeps a loaded
CI machine from turning that bounded wait into 503s. Overload past the cap (503 + Retry-After)
is a separate test.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import http.client
import json
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SERVE_CMD = [sys.executable, "-m", "nerdf.runtime.serve"]
BAD_EVERY = 10  # every BAD_EVERY-th request of a plan is a malformed one


@dataclass(frozen=True)
class Request:
    """One planned request and the status it must get."""

    method: str
    path: str
    body: bytes | None
    expect: int


def orbit_cameras(n: int = 12, radius: float = 4.0, height: float = 1.0) -> list[dict]:
    """n request bodies on a circle around the origin; every other one with its own size."""
    from nerdf.runtime.cameras import look_at

    cams = []
    for k, a in enumerate(np.linspace(0.0, 2 * np.pi, n, endpoint=False)):
        eye = np.array([radius * np.cos(a), radius * np.sin(a), height])
        cam = {"camera_to_world": look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0])).tolist()}
        if k % 2:
            cam.update(width=40, height=24, fov_y=50.0)
        cams.append(cam)
    return cams


BAD_REQUESTS = (
    Request("POST", "/render", b"{", 400),
    Request("POST", "/render", b'{"fx": -1}', 400),
    Request("POST", "/render", b'{"width": 5000, "height": 10}', 413),
    Request("POST", "/render", b'{"camera_to_world": [1, 2, 3]}', 400),
    Request("GET", "/nope", None, 404),
)


def request_plan(n: int, cameras: list[dict], bad_every: int = BAD_EVERY) -> list[Request]:
    """n requests: renders of the given cameras (png, one in four exr) and, every bad_every-th,
    a malformed request from BAD_REQUESTS. Deterministic."""
    plan = []
    for k in range(n):
        if bad_every and k % bad_every == bad_every - 1:
            plan.append(BAD_REQUESTS[(k // bad_every) % len(BAD_REQUESTS)])
            continue
        path = "/render?format=exr" if k % 4 == 3 else "/render"
        body = json.dumps(cameras[k % len(cameras)]).encode()
        plan.append(Request("POST", path, body, 200))
    return plan


def send(port: int, req: Request, timeout: float = 60.0) -> tuple[int, float, int]:
    """-> (status, seconds from connect to the last byte, body bytes); status 0 if the
    connection failed (counted as a failure, never as a success)."""
    t0 = time.perf_counter()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        conn.request(req.method, req.path, body=req.body,
                     headers={"Content-Type": "application/json"} if req.body else {})
        resp = conn.getresponse()
        data = resp.read()
        return resp.status, time.perf_counter() - t0, len(data)
    except OSError:
        return 0, time.perf_counter() - t0, 0
    finally:
        conn.close()


def run_load(port: int, plan: list[Request], concurrency: int) -> list[tuple[int, float, int]]:
    """Send the plan from ``concurrency`` threads; results in plan order."""
    with cf.ThreadPoolExecutor(concurrency) as pool:
        return list(pool.map(lambda r: send(port, r), plan))


def proc_memory_mb(pid: int) -> dict[str, float]:
    """VmRSS and VmHWM (peak resident set) of a process, in MiB (Linux /proc)."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key = line.split(":", 1)[0]
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(line.split()[1]) / 1024.0
    return out


def summarise(plan: list[Request], results: list[tuple[int, float, int]], wall_s: float,
              concurrency: int) -> dict:
    """Figures of one load run: status counts, mismatches, 5xx, latency percentiles, rate."""
    statuses = [r[0] for r in results]
    lat_ms = np.array([r[1] for r in results]) * 1000.0
    counts: dict[str, int] = {}
    for s in statuses:
        counts[str(s)] = counts.get(str(s), 0) + 1
    return {
        "requests": len(plan), "concurrency": concurrency,
        "statuses": dict(sorted(counts.items())),
        "n_5xx": sum(1 for s in statuses if s >= 500),
        "n_failed": sum(1 for s in statuses if s == 0),
        "n_unexpected": sum(1 for r, s in zip(plan, statuses) if s != r.expect),
        "p50_ms": round(float(np.percentile(lat_ms, 50)), 1),
        "p90_ms": round(float(np.percentile(lat_ms, 90)), 1),
        "p99_ms": round(float(np.percentile(lat_ms, 99)), 1),
        "max_ms": round(float(lat_ms.max()), 1),
        "rps": round(len(plan) / wall_s, 1), "wall_s": round(wall_s, 2),
    }


class ServeProcess:
    """``nerdf-serve MODEL --port 0 ...`` as a subprocess; its stderr is drained by a thread."""

    def __init__(self, model: Path, *args: str, start_timeout: float = 60.0) -> None:
        self.proc = subprocess.Popen([*SERVE_CMD, str(model), "--port", "0", *args],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self.port = 0
        ready = threading.Event()

        def read() -> None:
            for line in self.proc.stderr:
                self.lines.append(line.rstrip("\n"))
                if not self.port and " on http://127.0.0.1:" in line:
                    self.port = int(line.rsplit(":", 1)[1])
                    ready.set()
            ready.set()

        threading.Thread(target=read, daemon=True).start()
        if not ready.wait(start_timeout) or not self.port:
            self.proc.kill()
            raise RuntimeError(f"nerdf-serve did not start: {self.lines[-5:]}")

    def stop(self, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


def load_figures(model: Path, n_requests: int = 1000, concurrency: int = 8,
                 server_args: tuple[str, ...] = ("--max-concurrency", "2", "--queue-timeout", "10",
                                                 "--quiet"),
                 warmup: int = 50) -> tuple[dict, list[Request], list]:
    """Start a server, warm it up, run the load, stop it. -> (figures, plan, results)."""
    cameras = orbit_cameras()
    srv = ServeProcess(model, *server_args)
    try:
        run_load(srv.port, request_plan(warmup, cameras), concurrency)
        before = proc_memory_mb(srv.proc.pid)
        plan = request_plan(n_requests, cameras)
        t0 = time.perf_counter()
        results = run_load(srv.port, plan, concurrency)
        wall = time.perf_counter() - t0
        after = proc_memory_mb(srv.proc.pid)
        alive = srv.proc.poll() is None
    finally:
        code = srv.stop()
    figures = summarise(plan, results, wall, concurrency)
    figures.update({"server_args": list(server_args),
                    "server_rss_after_warmup_mib": round(before["VmRSS"], 1),
                    "server_rss_end_mib": round(after["VmRSS"], 1),
                    "server_peak_rss_mib": round(after["VmHWM"], 1),
                    "server_alive_after_load": alive, "server_exit_code": code})
    return figures, plan, results


# --------------------------------------------------------------------------- hostile clients


def _connect_from(address: str, port: int, timeout: float = 5.0) -> socket.socket:
    sock = socket.socket()
    sock.bind((address, 0))
    sock.settimeout(timeout)
    sock.connect(("127.0.0.1", port))
    return sock


class Flood:
    """Keeps ``count`` connections open from loopback addresses other than the renderers'
    (``per_address`` each, 127.0.0.<first>, <first + 1>, ...), reopening any the server closes;
    ``slow`` ones send one byte of a request head every ``slow_every`` seconds (a slowloris)."""

    def __init__(self, port: int, count: int, per_address: int, first: int, slow: bool = False,
                 slow_every: float = 0.5) -> None:
        import selectors

        self.port, self.slow, self.slow_every = port, slow, slow_every
        self.addresses = [f"127.0.0.{first + k // per_address}" for k in range(count)]
        self.socks: list[socket.socket | None] = [None] * count
        self.sel = selectors.DefaultSelector()
        self.opened = self.closed_by_server = self.refused = 0
        self.answers: dict[str, int] = {}
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _open(self, k: int) -> None:
        import selectors
        try:
            sock = _connect_from(self.addresses[k], self.port)
        except OSError:
            self.refused += 1
            self.socks[k] = None
            return
        sock.setblocking(False)
        self.socks[k] = sock
        self.sel.register(sock, selectors.EVENT_READ, k)
        self.opened += 1

    def start(self) -> "Flood":
        for k in range(len(self.socks)):
            self._open(k)
        self.thread.start()
        return self

    def _run(self) -> None:
        head = b"POST /render HTTP/1.1\r\nHost: x\r\nContent-Length: 2\r\n"
        sent = [0] * len(self.socks)
        next_byte = time.monotonic()
        while not self.stop.is_set():
            for key, _ in self.sel.select(0.05):
                k = key.data
                sock = key.fileobj
                try:
                    reply = sock.recv(4096)
                except OSError:
                    reply = b""
                if reply[:12].startswith(b"HTTP/1.1 "):
                    code = reply[9:12].decode()
                    self.answers[code] = self.answers.get(code, 0) + 1
                self.sel.unregister(sock)
                sock.close()
                self.closed_by_server += 1
                sent[k] = 0
                self._open(k)   # an attacker comes straight back
            if self.slow and time.monotonic() >= next_byte:
                next_byte = time.monotonic() + self.slow_every
                for k, sock in enumerate(self.socks):
                    if sock is not None and sent[k] < len(head):
                        try:
                            sock.send(head[sent[k]:sent[k] + 1])
                            sent[k] += 1
                        except OSError:
                            pass

    def close(self) -> None:
        self.stop.set()
        self.thread.join(10)
        for sock in self.socks:
            if sock is not None:
                sock.close()


def _get_health(port: int, address: str) -> tuple[int, float]:
    t0 = time.perf_counter()
    try:
        with _connect_from(address, port) as sock:
            sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
            reply = sock.recv(4096)
        return int(reply[9:12]), time.perf_counter() - t0
    except (OSError, ValueError):
        return 0, time.perf_counter() - t0


def _over_cap(port: int, per_address: int) -> tuple[list[socket.socket], int]:
    """(the connections opened from one address past the cap, how many were answered 503): exactly
    the excess should be refused, at once."""
    over = []
    for _ in range(per_address + 10):
        try:
            over.append(_connect_from("127.0.0.3", port))
        except OSError:
            break
    time.sleep(0.5)
    refused = 0
    for sock in over:
        sock.settimeout(0.05)
        try:
            if sock.recv(64).startswith(b"HTTP/1.1 503"):
                refused += 1
        except (socket.timeout, OSError):
            pass
    return over, refused


def _render_rounds(port: int, cameras: list[dict], renderers: int, renders_each: int,
                   min_seconds: float) -> tuple[list[Request], list[tuple[int, float, int]],
                                                list[tuple[int, float]], float]:
    """(the plan sent, its results, the /healthz probes made meanwhile, the wall seconds): rounds
    of ``renders_each`` renders a renderer until ``min_seconds`` have passed (at most 20)."""
    health: list[tuple[int, float]] = []
    done = threading.Event()

    def prober() -> None:
        while not done.is_set():
            health.append(_get_health(port, "127.0.0.2"))
            time.sleep(0.05)

    probe_thread = threading.Thread(target=prober, daemon=True)
    probe_thread.start()
    plan, results = [], []
    t1 = time.perf_counter()
    for _ in range(20):
        round_plan = request_plan(renderers * renders_each, cameras, bad_every=0)
        results += run_load(port, round_plan, renderers)
        plan += round_plan
        if time.perf_counter() - t1 >= min_seconds:
            break
    wall = time.perf_counter() - t1
    done.set()
    probe_thread.join(10)
    return plan, results, health, wall


def _health_figures(health: list[tuple[int, float]]) -> dict:
    """The /healthz figures: requests, failures, p50 / p99 / max latency in ms."""
    h_ms = np.array([t for _, t in health]) * 1000.0
    return {"healthz_requests": len(health),
            "healthz_failed": sum(1 for code, _ in health if code != 200),
            "healthz_p50_ms": round(float(np.percentile(h_ms, 50)), 1),
            "healthz_p99_ms": round(float(np.percentile(h_ms, 99)), 1),
            "healthz_max_ms": round(float(h_ms.max()), 1)}


def hostile_figures(model: Path, idle: int = 2000, slow: int = 50, renderers: int = 8,
                    renders_each: int = 25, per_address: int = 32, min_seconds: float = 12.0,
                    server_args: tuple[str, ...] = ("--max-concurrency", "2",
                                                    "--queue-timeout", "10", "--quiet")) -> dict:
    """Idle floods, slow senders and one over-cap address, all while ``renderers`` clients
    render: statuses, render and /healthz latency, refusals, server memory. Self-stopping: it
    ends when every renderer has sent ``renders_each`` renders, repeated (at most 20 rounds)
    until ``min_seconds`` have passed, so that the header deadline cuts the slow senders and
    the idle flood comes back while renders run."""
    from nerdf.runtime.serve import open_file_budget
    open_file_budget(2 * (idle + slow) + 1024)   # this client's sockets, too, need descriptors
    cameras = orbit_cameras()
    srv = ServeProcess(model, "--max-per-address", str(per_address), *server_args)
    out: dict = {"idle": idle, "slow": slow, "renderers": renderers,
                 "per_address_cap": per_address}
    floods = []
    try:
        run_load(srv.port, request_plan(20, cameras, bad_every=0), 4)   # warm-up
        before = proc_memory_mb(srv.proc.pid)
        t0 = time.perf_counter()
        per = per_address - 2          # under the cap: the floods are admitted and stay open
        floods.append(Flood(srv.port, idle, per, first=10).start())
        floods.append(Flood(srv.port, slow, per, first=10 + idle // per + 2, slow=True).start())
        out["flood_open_seconds"] = round(time.perf_counter() - t0, 2)
        over, refused = _over_cap(srv.port, per_address)
        out["over_cap_connections"], out["over_cap_refused_503"] = len(over), refused
        plan, results, health, wall = _render_rounds(srv.port, cameras, renderers, renders_each,
                                                     min_seconds)
        after = proc_memory_mb(srv.proc.pid)
        for sock in over:
            sock.close()
        out.update(summarise(plan, results, wall, renderers))
        out.update(_health_figures(health))
        out.update({"idle_reopened": floods[0].closed_by_server,
                    "idle_answers": floods[0].answers, "slow_answers": floods[1].answers,
                    "flood_connect_failures": floods[0].refused + floods[1].refused,
                    "server_rss_before_mib": round(before["VmRSS"], 1),
                    "server_rss_end_mib": round(after["VmRSS"], 1),
                    "server_peak_rss_mib": round(after["VmHWM"], 1),
                    "server_alive": srv.proc.poll() is None})
    finally:
        for flood in floods:
            flood.close()
        out["server_exit_code"] = srv.stop()
    return out


# --------------------------------------------------------------------------- fair share


def _render_from(port: int, address: str, body: bytes, timeout: float = 60.0
                 ) -> tuple[int, float]:
    """POST /render from a given loopback source address -> (status, seconds); 0 on failure."""
    t0 = time.perf_counter()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout,
                                      source_address=(address, 0))
    try:
        conn.request("POST", "/render", body=body, headers={"Content-Type": "application/json"})
        resp = conn.getresponse()
        resp.read()
        return resp.status, time.perf_counter() - t0
    except OSError:
        return 0, time.perf_counter() - t0
    finally:
        conn.close()


def _counts(statuses: list[int]) -> dict[str, int]:
    out: dict[str, int] = {}
    for status in statuses:
        out[str(status)] = out.get(str(status), 0) + 1
    return dict(sorted(out.items()))


def fair_share_figures(port: int, large_clients: int = 12, large: tuple[int, int] = (640, 480),
                       small: tuple[int, int] = (48, 32), small_requests: int = 10,
                       small_clients: int = 1, head_start: float = 1.0) -> dict:
    """One address floods, another renders small frames (issue 23): ``large_clients`` threads
    from 127.0.0.2 send large renders back to back (a 503 is retried at once, as a hostile
    client would) while ``small_clients`` threads from 127.0.0.1 send ``small_requests`` small
    ones between them, one after another, once the flood has had ``head_start`` seconds to
    fill the slots and the queue. -> per-address answer counts and the small renders' latency
    (every answer, 503s included, client side)."""
    big = json.dumps({"width": large[0], "height": large[1]}).encode()
    little = json.dumps({"width": small[0], "height": small[1]}).encode()
    done = threading.Event()
    flood: list[tuple[int, float]] = []

    def flooder() -> None:
        while not done.is_set():
            flood.append(_render_from(port, "127.0.0.2", big))

    threads = [threading.Thread(target=flooder, daemon=True) for _ in range(large_clients)]
    for thread in threads:
        thread.start()
    time.sleep(head_start)
    with cf.ThreadPoolExecutor(small_clients) as pool:
        smalls = list(pool.map(lambda _: _render_from(port, "127.0.0.1", little),
                               range(small_requests)))
    done.set()
    for thread in threads:
        thread.join(120)
    lat_ms = np.array([t for _, t in smalls]) * 1000.0
    large_ms = np.array([t for s, t in flood if s == 200] or [float("nan")]) * 1000.0
    return {"large_clients": large_clients, "large": f"{large[0]}x{large[1]}",
            "small_clients": small_clients, "small": f"{small[0]}x{small[1]}",
            "answers": {"127.0.0.2 (large)": _counts([s for s, _ in flood]),
                        "127.0.0.1 (small)": _counts([s for s, _ in smalls])},
            "small_p50_ms": round(float(np.percentile(lat_ms, 50)), 1),
            "small_p99_ms": round(float(np.percentile(lat_ms, 99)), 1),
            "small_max_ms": round(float(lat_ms.max()), 1),
            "large_200_p50_ms": round(float(np.nanpercentile(large_ms, 50)), 1)}


def long_line_check(port: int, size: int = 200_000) -> dict:
    """A request line of ``size`` bytes from a plain socket: the status it reads (414 when the
    server lingers before closing) or the socket error it gets instead (ECONNRESET without)."""
    payload = b"GET /" + b"a" * size + b" HTTP/1.1\r\nHost: x\r\n\r\n"
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        try:
            sock.sendall(payload)
            data = b""
            while chunk := sock.recv(65536):
                data += chunk
        except OSError as err:
            return {"request_line_bytes": size, "status": None,
                    "error": errno_name(err)}
    status = int(data[9:12]) if data.startswith(b"HTTP/1.1 ") else None
    return {"request_line_bytes": size, "status": status, "error": None}


def errno_name(err: OSError) -> str:
    import errno
    return errno.errorcode.get(err.errno or 0, type(err).__name__)


def fairness_figures(model: Path, server_args: tuple[str, ...] = ("--quiet",), **kwargs) -> dict:
    """A server with the default slots and queue: the fair-share run and the long-line check."""
    srv = ServeProcess(model, *server_args)
    try:
        run_load(srv.port, request_plan(8, orbit_cameras(), bad_every=0), 2)   # warm-up
        out = {"server_args": list(server_args), "fair_share": fair_share_figures(srv.port,
                                                                                  **kwargs)}
        out["long_line"] = long_line_check(srv.port)
        out["server_alive"] = srv.proc.poll() is None
    finally:
        out["server_exit_code"] = srv.stop()
    return out


def build_tiny_model(path: Path) -> Path:
    """Export a tiny random-weight NeRDF student (bounded orbit scene, 48x32 default camera),
    the model tests/test_serve.py serves (the tests' helper: this script runs from a checkout)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from helpers.tiny_model import export_tiny_model

    return export_tiny_model(path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, help="model to serve (default: a tiny exported one)")
    p.add_argument("--requests", type=int, default=1000)
    p.add_argument("--concurrency", type=int, default=8)
    p.add_argument("--max-concurrency", default="2", help="the server's render slots")
    p.add_argument("--queue-timeout", default="10", help="the server's wait for a slot (s)")
    p.add_argument("--hostile", action="store_true",
                   help="renders while --idle idle and --slow slow connections flood the server "
                        "from other loopback addresses, and one address exceeds the cap; then "
                        "the fair-share run (12 large renders from 127.0.0.2, small ones from "
                        "127.0.0.1) and the 200 kB request line")
    p.add_argument("--idle", type=int, default=2000)
    p.add_argument("--slow", type=int, default=50)
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="nerdf-load-") as tmp:
        model = args.model or build_tiny_model(Path(tmp) / "scene.onnx")
        if args.hostile:
            figures = hostile_figures(model, args.idle, args.slow, args.concurrency,
                                      max(1, args.requests // args.concurrency))
            figures["fairness"] = fairness_figures(model)
            print(json.dumps(figures))
            fair = figures["fairness"]
            ok = (figures["n_5xx"] == 0 and figures["n_failed"] == 0
                  and figures["healthz_failed"] == 0
                  and set(fair["fair_share"]["answers"]["127.0.0.1 (small)"]) == {"200"}
                  and fair["long_line"]["status"] == 414)
            return 0 if ok else 1
        figures, _, _ = load_figures(model, args.requests, args.concurrency,
                                     ("--max-concurrency", args.max_concurrency,
                                      "--queue-timeout", args.queue_timeout, "--quiet"))
    print(json.dumps(figures))
    return 0 if figures["n_5xx"] == 0 and figures["n_unexpected"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
