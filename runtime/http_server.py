"""The HTTP/1.1 front of nerdf-serve: one asyncio event loop that idle, slow and abusive clients
cannot starve (standard library only).

Why an event loop and not a thread per connection: a connection that has sent nothing, or sends
one byte a second, is then a suspended coroutine of a few kilobytes instead of a thread, so
thousands of them cost no render slot and no /healthz answer waits behind them. Renders are the
only blocking work; they run in a small thread pool (onnxruntime releases the GIL).

What bounds a client
- ``max_per_address`` connections open at once from one client address, ``max_connections``
  from all: past either, a canned 503 (Retry-After) is written at once and the socket closed,
  without reading the request, so one address's flood never reaches another address's slots.
- ``header_timeout`` seconds from accept to the end of the request head, ``body_timeout`` for
  the body once the head is in, ``write_timeout`` for a slow reader to take the answer: a
  connection past its deadline gets 408 (or nothing, while answering) and is closed.
- ``max_header_bytes`` for the request line and headers together (414 when the request line
  alone is past it, 431 otherwise).
Every response closes its connection ("Connection: close"). An error answer (4xx, 5xx, the
canned 503s included) is a lingering close: the answer is written, our side shut for writing,
and the client's input read and discarded until it closes, for at most ``linger_timeout``
seconds and ``linger_bytes`` bytes. Closing a socket with unread input makes the kernel send a
reset, and a client still sending (a 200 kB request line, a body over the limit) would then see
ECONNRESET instead of its status. A lingering connection has been answered: it no longer counts
against the connection caps, and at most MAX_LINGERING linger at once. Shutdown (``shutdown()``) stops
accepting, hangs up on connections still waiting for their request, lets the requests in
progress finish, then ``serve_forever`` returns.

The application (serve.NerdfApp) sees a parsed ``Request`` and returns a ``Response``; it may
call ``Request.read_body`` (deadline and size limit enforced here).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import socket
import sys
import threading
import time
from http import HTTPStatus
from typing import Any, Awaitable, Callable

KNOWN_METHODS = ("GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS", "TRACE", "CONNECT")
_DISCONNECTS = (BrokenPipeError, ConnectionResetError, ConnectionAbortedError)
MAX_LINGERING = 256   # answered connections lingering at once, all addresses together: they no
#                       longer count as open (against the caps), so they are bounded here; past
#                       it, a plain close. nerdf-serve's open-file budget includes them.


@dataclasses.dataclass(frozen=True)
class ConnectionLimits:
    """What one connection may cost the server (see the module docstring); the defaults are
    nerdf-serve's."""

    max_connections: int = 4096       # connections open at once, all client addresses together
    max_per_address: int = 32         # connections open at once from one client address
    header_timeout: float = 5.0       # seconds from accept to the end of the request head
    body_timeout: float = 10.0        # seconds from the end of the head to the end of the body
    write_timeout: float = 30.0       # seconds for a slow reader to take the whole answer
    max_header_bytes: int = 16384     # request line and headers together
    linger_timeout: float = 2.0       # seconds an error answer's connection is drained, at most
    linger_bytes: int = 1 << 20       # bytes of client input drained then, at most


class HTTPError(Exception):
    """An answer other than 200: status, a message for the JSON body, extra headers."""

    def __init__(self, status: int, message: str, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status = int(status)
        self.message = message
        self.headers = headers or {}


@dataclasses.dataclass
class Response:
    status: int
    body: bytes
    content_type: str = "application/json"
    headers: dict[str, str] = dataclasses.field(default_factory=dict)


def json_bytes(obj: Any) -> bytes:
    """Compact UTF-8 JSON with a trailing newline (curl-friendly)."""
    return (json.dumps(obj, separators=(",", ":"), allow_nan=False) + "\n").encode("utf-8")


def error_response(err: HTTPError) -> Response:
    return Response(err.status, json_bytes({"error": err.message}), "application/json",
                    err.headers)


class Request:
    """A parsed request head; ``read_body(limit)`` reads a Content-Length body within the
    connection's body deadline (HTTPError 411 / 400 / 413 for missing, bad or oversize)."""

    def __init__(self, method: str, target: str, version: str, headers: dict[str, str],
                 peer: str, reader: asyncio.StreamReader, limits: ConnectionLimits) -> None:
        self.method, self.target, self.version = method, target, version
        self.headers, self.peer = headers, peer
        self._reader, self._limits = reader, limits

    async def read_body(self, limit: int, drain_limit: int) -> bytes:
        if "transfer-encoding" in self.headers:
            raise HTTPError(411, "chunked request bodies are not accepted; send Content-Length")
        text = self.headers.get("content-length")
        if text is None:
            raise HTTPError(411, f"{self.method} needs a Content-Length header")
        try:
            length = int(text)
            if length < 0 or not text.strip().isdigit():
                raise ValueError
        except ValueError:
            raise HTTPError(400, f"Content-Length {text[:30]!r} is not a byte count") from None
        try:
            if length > limit:
                if length <= drain_limit:  # read and drop it, so the client reads our answer
                    await asyncio.wait_for(self._reader.readexactly(length),
                                           self._limits.body_timeout)
                raise HTTPError(413, f"request body is {length} bytes, more than this server's "
                                     f"limit of {limit} bytes (--max-body)")
            return await asyncio.wait_for(self._reader.readexactly(length),
                                          self._limits.body_timeout)
        except asyncio.IncompleteReadError:
            raise ConnectionResetError("client closed the connection inside the request "
                                       "body") from None
        except asyncio.TimeoutError:
            raise HTTPError(408, f"the request body did not arrive within "
                                 f"{self._limits.body_timeout:g} s") from None


App = Callable[[Request], Awaitable[Response]]


def _status_line(status: int) -> str:
    try:
        phrase = HTTPStatus(status).phrase
    except ValueError:
        phrase = "Error"
    return f"HTTP/1.1 {status} {phrase}\r\n"


def _head(response: Response) -> bytes:
    lines = [_status_line(response.status),
             "Server: nerdf-serve\r\n",
             f"Date: {time.strftime('%a, %d %b %Y %H:%M:%S GMT', time.gmtime())}\r\n",
             f"Content-Type: {response.content_type}\r\n",
             f"Content-Length: {len(response.body)}\r\n",
             "Cache-Control: no-store\r\n"]
    lines += [f"{k}: {v}\r\n" for k, v in response.headers.items()]
    lines.append("Connection: close\r\n\r\n")
    return "".join(lines).encode("latin-1")


def canned(status: int, message: str, headers: dict[str, str] | None = None) -> bytes:
    """A whole response (head and JSON body) as bytes, for answers written without a request."""
    response = error_response(HTTPError(status, message, headers))
    return _head(response) + response.body


def parse_head(data: bytes) -> tuple[str, str, str, dict[str, str]]:
    """Request line and headers -> (method, target, version, headers with lower-case names).

    Raises HTTPError 400 (malformed), 505 (not HTTP/1.0 or 1.1), 501 (unknown method)."""
    try:
        text = data.decode("latin-1")
    except UnicodeDecodeError:  # pragma: no cover - latin-1 decodes every byte
        raise HTTPError(400, "request head is not text") from None
    lines = text.split("\r\n")
    parts = lines[0].split(" ")
    if len(parts) == 2 and parts[0] in KNOWN_METHODS:
        raise HTTPError(505, "HTTP/0.9 requests are not supported; send HTTP/1.0 or 1.1")
    if len(parts) != 3 or not parts[0] or not parts[1]:
        raise HTTPError(400, f"malformed request line {lines[0][:80]!r}")
    method, target, version = parts
    if not version.startswith("HTTP/"):
        raise HTTPError(400, f"malformed request line {lines[0][:80]!r}")
    if version not in ("HTTP/1.0", "HTTP/1.1"):
        raise HTTPError(505, f"{version[:20]} is not supported; send HTTP/1.0 or 1.1")
    if method not in KNOWN_METHODS:
        raise HTTPError(501, f"method {method[:20]!r} is not implemented")
    headers: dict[str, str] = {}
    for line in lines[1:]:
        if not line:
            continue
        name, sep, value = line.partition(":")
        if not sep or not name or name != name.strip() or " " in name:
            raise HTTPError(400, f"malformed header line {line[:80]!r}")
        key, value = name.lower(), value.strip()
        if key in headers and key == "content-length" and headers[key] != value:
            raise HTTPError(400, "conflicting Content-Length headers")
        headers[key] = value
    return method, target, version, headers


class EventLoopHTTPServer:
    """Serve ``app`` on a bound socket; ``serve_forever()`` blocks (in any one thread) until
    ``shutdown()`` is called from another thread."""

    def __init__(self, address: tuple[str, int], app: App, limits: ConnectionLimits,
                 log: Callable[[str], None] | None = None) -> None:
        family = socket.AF_INET6 if ":" in address[0] else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._sock.bind(address)
            self._sock.listen(1024)
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)
        self.server_address = self._sock.getsockname()
        self.app, self.limits, self.log = app, limits, log
        self.stats = {"refused_per_address": 0, "refused_total": 0, "header_timeouts": 0,
                      "disconnects": 0, "open": 0, "peak_open": 0}
        self._per_address: dict[str, int] = {}
        self._waiting: set[asyncio.StreamWriter] = set()   # connected, no request head yet
        self._lingering: set[asyncio.StreamWriter] = set()  # answered, draining before close
        self._busy: set[asyncio.Task] = set()               # requests being answered
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._stopped = threading.Event()
        self._started = threading.Event()

    # ------------------------------------------------------------------------- lifecycle

    def serve_forever(self, poll_interval: float = 0.5) -> None:  # poll_interval: API compat
        asyncio.run(self._main())

    def shutdown(self) -> None:
        """Stop accepting, close idle connections, finish requests in progress; returns when
        serve_forever has returned (call from another thread than serve_forever's)."""
        self._started.wait(10)
        if self._loop is not None and self._stop is not None and not self._stopped.is_set():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                self._loop.call_soon_threadsafe(self._stop.set)
        self._stopped.wait()

    def server_close(self) -> None:
        with contextlib.suppress(OSError):
            self._sock.close()

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        server = await asyncio.start_server(self._connection, sock=self._sock,
                                            limit=self.limits.max_header_bytes + 4)
        self._started.set()
        try:
            await self._stop.wait()
        finally:
            server.close()
            for writer in list(self._waiting):   # no request yet: nobody is owed an answer
                writer.transport.abort()
            for writer in list(self._lingering):  # answered already
                writer.transport.abort()
            if self._busy:
                await asyncio.gather(*self._busy, return_exceptions=True)
            self._stopped.set()

    # ------------------------------------------------------------------------- connections

    async def _connection(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
                          ) -> None:
        peer = (writer.get_extra_info("peername") or ("?",))[0]
        total = self.stats["open"]
        if total >= self.limits.max_connections:
            self.stats["refused_total"] += 1
            await self._refuse(reader, writer, "too many connections; retry later")
            return
        if self._per_address.get(peer, 0) >= self.limits.max_per_address:
            self.stats["refused_per_address"] += 1
            await self._refuse(reader, writer, f"too many connections from {peer} (at most "
                                               f"{self.limits.max_per_address}); retry later")
            return
        self._per_address[peer] = self._per_address.get(peer, 0) + 1
        self.stats["open"] += 1
        self.stats["peak_open"] = max(self.stats["peak_open"], self.stats["open"])
        self._waiting.add(writer)
        task = asyncio.current_task()
        linger = False
        try:
            linger = await self._serve_one(reader, writer, peer, task)
        finally:
            self._waiting.discard(writer)
            self._busy.discard(task)
            self.stats["open"] -= 1
            left = self._per_address.get(peer, 1) - 1
            if left > 0:
                self._per_address[peer] = left
            else:
                self._per_address.pop(peer, None)
            if linger and len(self._lingering) < MAX_LINGERING:
                await self._linger(reader, writer)
            writer.close()

    async def _refuse(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                      message: str) -> None:
        """A canned 503 without reading the request, then a lingering close while fewer than
        MAX_LINGERING do so (past that, a plain close: the flood is the client's)."""
        writer.write(canned(503, message, {"Retry-After": "1"}))
        with contextlib.suppress(Exception):
            await asyncio.wait_for(writer.drain(), 1.0)
            if len(self._lingering) < MAX_LINGERING:
                await self._linger(reader, writer)
        writer.close()

    async def _linger(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """After an error answer: shut our side for writing, then read and discard the client's
        input until it closes, within the linger limits (the module docstring says why)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.limits.linger_timeout
        left = self.limits.linger_bytes
        self._lingering.add(writer)
        try:
            if writer.can_write_eof():
                writer.write_eof()
            while left > 0 and loop.time() < deadline:
                chunk = await asyncio.wait_for(reader.read(min(65536, left)),
                                               deadline - loop.time())
                if not chunk:
                    break
                left -= len(chunk)
        except (asyncio.TimeoutError, OSError, RuntimeError):
            pass   # past the deadline, or the client is gone: close now
        finally:
            self._lingering.discard(writer)

    async def _serve_one(self, reader, writer, peer: str, task) -> bool:
        """Read, answer and log one request -> whether to close lingering (an error answer
        was written)."""
        t0 = time.perf_counter()
        label = "-"
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"),
                                          self.limits.header_timeout)
        except asyncio.TimeoutError:
            self.stats["header_timeouts"] += 1
            self._waiting.discard(writer)
            return await self._answer(writer, error_response(HTTPError(
                408, f"the request head did not arrive within {self.limits.header_timeout:g} "
                     f"s")), peer, label, t0)
        except asyncio.LimitOverrunError:
            self._waiting.discard(writer)
            return await self._answer(writer, error_response(
                await self._oversized_head(reader)), peer, label, t0)
        except (asyncio.IncompleteReadError, *_DISCONNECTS):
            return False  # closed before a whole request: nobody to answer
        self._waiting.discard(writer)
        self._busy.add(task)
        label = head.split(b"\r\n", 1)[0][:200].decode("latin-1")
        method = ""
        try:
            method, target, version, headers = parse_head(head[:-4])
            response = await self.app(Request(method, target, version, headers, peer, reader,
                                              self.limits))
        except HTTPError as err:
            response = error_response(err)
        except _DISCONNECTS:
            self._disconnected(peer, label)
            return False
        self._busy.discard(task)   # answered below: shutdown need not wait for the linger
        return await self._answer(writer, response, peer, label, t0,
                                  head_only=method == "HEAD")

    async def _oversized_head(self, reader: asyncio.StreamReader) -> HTTPError:
        """414 when the request line alone is over max_header_bytes, 431 when the headers
        are. The bytes already buffered tell which; reading them starts the drain."""
        limit = self.limits.max_header_bytes
        buffered = await reader.read(limit + 4)   # in the buffer already: returns at once
        if b"\r\n" not in buffered[:limit + 2]:
            return HTTPError(414, f"the request line exceeds {limit} bytes")
        return HTTPError(431, f"request line and headers exceed {limit} bytes")

    async def _answer(self, writer, response: Response, peer: str, label: str, t0: float,
                      head_only: bool = False) -> bool:
        """Write the response -> whether it was an error answer written whole, whose
        connection closes lingering (the module docstring says why)."""
        return await self._write(writer, response, peer, label, t0, head_only) and \
            response.status >= 400

    async def _write(self, writer, response: Response, peer: str, label: str, t0: float,
                     head_only: bool = False) -> bool:
        """-> whether the whole response was written (False: the client went away)."""
        data = _head(response) + (b"" if head_only else response.body)
        try:
            writer.write(data)
            await asyncio.wait_for(writer.drain(), self.limits.write_timeout)
        except (asyncio.TimeoutError, *_DISCONNECTS):
            self._disconnected(peer, label)
            return False
        if self.log is not None:
            extra = (f" render={response.headers['X-Nerdf-Render-Ms']}ms"
                     if "X-Nerdf-Render-Ms" in response.headers else "")
            self.log(f"{peer} [{time.strftime('%d/%b/%Y %H:%M:%S')}] \"{label}\" "
                     f"{response.status} {len(response.body)}B "
                     f"{1000.0 * (time.perf_counter() - t0):.1f}ms{extra}")
        return True

    def _disconnected(self, peer: str, label: str) -> None:
        self.stats["disconnects"] += 1
        if self.log is not None:
            self.log(f"{peer} [{time.strftime('%d/%b/%Y %H:%M:%S')}] client disconnected: "
                     f"{label}")


def stderr_log(line: str) -> None:
    sys.stderr.write(line + "\n")
