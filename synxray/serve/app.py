"""The ``synxray serve`` web app: one page, one WebSocket, the newest request rendered, stale ones dropped.

Scheduling
----------
Per connection a reader task validates each message and puts it in a
one-slot mailbox, replacing (dropping) any request still waiting there; a
render task takes the newest request, renders it on the server's single
render thread (one render at a time for the whole server, whatever the
number of pages) and sends the frame.  So a page that sends faster than the
server renders sees every frame belong to its newest pose, never a backlog.
A bad message gets ``{"type": "error", "id": ..., "message": ...}`` and the
connection keeps going.

Progressive frames: a request is first rendered as a preview within the
simulator's frame budget (header ``"stage": "preview"``,
:meth:`synxray.serve.simulator.Simulator.render_preview`) when the pose is
being dragged (it arrives within :data:`DRAG_S` of the previous request,
which itself came within :data:`DRAG_S` of its predecessor) or when its
full-quality frame would not fit the budget
(:meth:`synxray.serve.simulator.Simulator.final_estimate`, the last such
render timed; a first one counts as too slow).  The full-quality frame of the
same request (``"stage": "final"``, what its ``synxray carm`` command line
writes) follows only once the hand has been still for :data:`SETTLE_S` after
that preview was sent (no newer request): a final frame cannot be
interrupted once started (seconds on a real CT on a CPU), so it is not
started while requests keep coming.  A request whose full-quality frame fits
the budget, after a pause, is rendered at full quality at once.

Safety: the page can name no file (the CT is fixed when the server starts);
requests under a host name other than the loopback names, the address
the server was started on (for ``0.0.0.0``: this machine's names and
addresses) and the names given with ``--allow-host`` are refused, whatever
the bind address (DNS rebinding), and so are WebSocket connections
from another origin (a web page elsewhere trying to reach this local
server); requests are capped at
:data:`synxray.serve.request.MAX_MESSAGE_BYTES` (answered with an error) and
the WebSocket layer closes a connection on messages over 1 MiB.

Connections: a connection that sends nothing for :data:`IDLE_S` seconds, or takes
that long to send one HTTP request head (a slow-header client), is closed; a
WebSocket page stays open through that because the server pings it every
``IDLE_S / 3`` seconds and the browser answers.  At most :data:`MAX_CONNECTIONS`
connections are open at once; one past the cap is answered 503 and closed at
once (:func:`make_server`).  A server reachable from other machines
(``--host`` other than loopback) also needs a random token (:func:`new_token`):
the page is opened as ``/?token=...``, which sets a cookie for the page's
own requests, and any request with neither is refused with 403.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import secrets
import socket
import sys
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from http.cookies import CookieError, SimpleCookie
from importlib import resources
from urllib.parse import parse_qs, urlsplit

from synxray.serve.request import RequestError, parse_request
from synxray.serve.simulator import Simulator

__all__ = [
    "create_app",
    "make_server",
    "bind_socket",
    "serve_in_thread",
    "WS_MAX_BYTES",
    "LOOPBACK_HOSTS",
    "allowed_hosts_for",
    "reachable_address",
    "new_token",
    "IDLE_S",
    "MAX_CONNECTIONS",
]

#: A connection that sends nothing for this long (s), or takes this long for one request head, is closed.
IDLE_S = 30.0
#: Most connections open at once (HTTP and WebSocket together); more are answered 503 and closed.
MAX_CONNECTIONS = 256

#: Two gaps this short (s) between three requests make a drag: preview first.
DRAG_S = 0.25
#: After a preview, the final frame is rendered when no newer request has come within this time (s): the hand
#: has stopped (a 60 Hz drag sends every 17 ms; a final frame, once started, blocks the render thread).
SETTLE_S = 0.15
#: Transport-level cap (the WebSocket layer closes the connection above it).
WS_MAX_BYTES = 1 << 20
_CSP = (
    "default-src 'self'; img-src 'self' blob: data:; connect-src 'self'; style-src 'self'; "
    "script-src 'self'; object-src 'none'; frame-ancestors 'none'; base-uri 'none'"
)


class _Renderer:
    """The server's one render thread, shared by every connection."""

    def __init__(self, sim: Simulator):
        self.sim = sim
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="synxray-render")

    async def render(self, req, extra) -> bytes:
        return await asyncio.get_running_loop().run_in_executor(self._pool, self.sim.render, req, extra)

    async def preview(self, req, extra) -> tuple[bytes, bool]:
        return await asyncio.get_running_loop().run_in_executor(self._pool, self.sim.render_preview, req, extra)

    def close(self):
        self._pool.shutdown(wait=True, cancel_futures=True)


class _Session:
    """One page's connection: a reader filling a one-slot mailbox, a renderer emptying it."""

    def __init__(self, ws, renderer: _Renderer):
        self.ws, self.renderer, self.sim = ws, renderer, renderer.sim
        self.pending = None
        self.gaps = (float("inf"), float("inf"))  # seconds between the last three requests
        self._last = None
        self.wake = asyncio.Event()
        self.dropped = 0
        self._send_lock = asyncio.Lock()

    async def _send_text(self, obj):
        async with self._send_lock:
            await self.ws.send_text(json.dumps(obj, allow_nan=False))

    async def error(self, message: str, request_id=None):
        await self._send_text({"type": "error", "id": request_id, "message": message})

    async def reader(self):
        from starlette.websockets import WebSocketDisconnect

        while True:
            try:
                msg = await self.ws.receive()
            except WebSocketDisconnect:
                return
            if msg["type"] == "websocket.disconnect":
                return
            text = msg.get("text")
            try:
                req = parse_request(
                    text if text is not None else msg.get("bytes") or b"", self.sim.limits, self.sim.defaults
                )
            except RequestError as exc:
                await self.error(str(exc), exc.request_id)
                continue
            if self.pending is not None:
                self.dropped += 1  # superseded before it was rendered
            now = time.monotonic()
            self.gaps = (self.gaps[1], float("inf") if self._last is None else now - self._last)
            self._last = now
            self.pending = req
            self.wake.set()

    async def render_loop(self):
        while True:
            await self.wake.wait()
            self.wake.clear()
            req, self.pending = self.pending, None
            if req is None:
                continue
            est = self.sim.final_estimate(req)
            # a save asks for the file its command line writes: never a preview
            if not req.save and (max(self.gaps) < DRAG_S or est is None or est > self.sim.budget_s):
                sent = await self._render_send(req, preview=True)
                if sent is None or sent:  # failed, or the preview was already the final frame
                    continue
                try:  # a newer request within SETTLE_S: the hand still moves, no final frame for this one
                    await asyncio.wait_for(self.wake.wait(), SETTLE_S)
                    continue
                except asyncio.TimeoutError:
                    pass
                if self.pending is not None:
                    continue
            await self._render_send(req, preview=False)

    async def _render_send(self, req, preview: bool):
        """Render and send one frame; returns whether it was final (None when the render failed)."""
        try:
            if preview:
                frame, final = await self.renderer.preview(req, {"dropped": self.dropped})
            else:
                frame, final = await self.renderer.render(req, {"dropped": self.dropped}), True
        except (ValueError, TypeError) as exc:  # e.g. a geometry the projector refuses
            await self.error(f"cannot render this view: {exc}", req.id)
            return None
        except Exception as exc:  # noqa: BLE001 -- a failed render must not end the session
            traceback.print_exc(file=sys.stderr)
            await self.error(f"render failed ({type(exc).__name__}: {exc}); see the server's log", req.id)
            return None
        async with self._send_lock:
            await self.ws.send_bytes(frame)
        return final


def _same_origin(ws) -> bool:
    origin = ws.headers.get("origin")
    if origin is None:
        return True  # not a browser page (scripts, tests)
    return urlsplit(origin).netloc == ws.headers.get("host", "")


#: Host names the app answers to by default (a page reached under any other name, e.g. through
#: DNS rebinding of an attacker's domain to 127.0.0.1, gets 400).
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
_WILDCARD_BINDS = ("0.0.0.0", "::", "")


def _host_name(header) -> str | None:
    """The host part of a ``Host`` header, lower case, without port or brackets (``[::1]:8000`` -> ``::1``)."""
    if not isinstance(header, str) or not header or len(header) > 255:
        return None
    h = header.strip().lower()
    if h.startswith("["):  # an IPv6 literal, RFC 3986
        end = h.find("]")
        if end < 0 or (h[end + 1 :] and not (h[end + 1] == ":" and h[end + 2 :].isdigit())):
            return None
        return h[1:end] or None
    if h.count(":") == 1:
        h, port = h.split(":")
        if not port.isdigit():
            return None
    elif ":" in h:
        return None  # an unbracketed IPv6 literal is not a valid Host header
    return h.rstrip(".") or None


def allowed_hosts_for(bind_host: str, extra=()) -> tuple:
    """The names the ``Host`` header may carry for a server bound to ``bind_host``.

    Always an allow-list, whatever the bind address (DNS rebinding: a page of
    ``evil.com`` re-pointed at this machine sends ``Host: evil.com``): the
    loopback names, the bind address itself and, for a wildcard bind
    (``0.0.0.0``, ``::``), this machine's host name, fully qualified name and
    the addresses they resolve to; plus ``extra`` (``--allow-host NAME``), the
    deliberate exceptions.
    """
    names = {*LOOPBACK_HOSTS}
    b = _host_name(bind_host if ":" not in bind_host or bind_host.startswith("[") else f"[{bind_host}]")
    if bind_host.strip("[]") in _WILDCARD_BINDS:
        for n in {socket.gethostname(), socket.getfqdn()}:
            if n:
                names.add(n.lower().rstrip("."))
                try:
                    names.update(ai[4][0].split("%")[0].lower() for ai in socket.getaddrinfo(n, None))
                except OSError:
                    pass
    elif b:
        names.add(b)
    for e in extra or ():
        n = _host_name(e if ":" not in e or e.startswith("[") else f"[{e}]")
        if n is None or n == "*":
            raise ValueError(f"--allow-host {e!r} is not a host name or address; give one name per option")
        names.add(n)
    return tuple(sorted(names))


class _HostAllowList:
    """ASGI middleware: answer only requests whose ``Host`` names one of ``allowed`` (else 400)."""

    def __init__(self, app, allowed):
        self.app = app
        self.allowed = frozenset(str(a).lower() for a in allowed)
        self.any = "*" in self.allowed  # tests and notebooks only; the CLI never passes it

    async def __call__(self, scope, receive, send):
        if self.any or scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        from starlette.datastructures import Headers
        from starlette.responses import PlainTextResponse

        if _host_name(Headers(scope=scope).get("host")) in self.allowed:
            await self.app(scope, receive, send)
            return
        await PlainTextResponse("Invalid host header", status_code=400)(scope, receive, send)


def new_token() -> str:
    """A random access token for a server reachable from other machines (128 bits, URL-safe text)."""
    return secrets.token_urlsafe(16)


class _TokenGate:
    """ASGI middleware: answer only requests carrying ``token`` (query ``?token=`` or the cookie it sets), else 403.

    A request with the token in its query gets a ``SameSite=Strict`` cookie, so the page's own
    requests (``/sim.js``, the ``/ws`` WebSocket) need not repeat it.
    """

    def __init__(self, app, token: str):
        self.app = app
        self.token = token.encode()

    def _ok(self, value) -> bool:
        return isinstance(value, str) and hmac.compare_digest(value.encode(), self.token)

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        from starlette.datastructures import Headers
        from starlette.responses import PlainTextResponse

        port = (scope.get("server") or ("", 0))[1]
        name = f"synxray_token_{port}"  # cookies are per host, not per port: one name per server
        query = (parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token") or [None])[0]
        cookie = None
        try:
            jar = SimpleCookie(Headers(scope=scope).get("cookie", ""))
            cookie = jar[name].value if name in jar else None
        except CookieError:
            pass
        if self._ok(query):
            if scope["type"] == "http":
                set_cookie = f"{name}={self.token.decode()}; Path=/; HttpOnly; SameSite=Strict".encode()

                async def send_with_cookie(message):
                    if message["type"] == "http.response.start":
                        message = {**message, "headers": [*message.get("headers", []), (b"set-cookie", set_cookie)]}
                    await send(message)

                await self.app(scope, receive, send_with_cookie)
                return
            await self.app(scope, receive, send)
            return
        if self._ok(cookie):
            await self.app(scope, receive, send)
            return
        await PlainTextResponse(
            "This simulator needs its access token: open the address 'synxray serve' printed (it ends in ?token=...)",
            status_code=403,
        )(scope, receive, send)


def create_app(sim: Simulator, allowed_hosts=LOOPBACK_HOSTS, token: str | None = None):
    """The Starlette app serving the page, its static files and the ``/ws`` WebSocket for ``sim``.

    ``allowed_hosts``: the names the ``Host`` header may carry (:func:`allowed_hosts_for`; ``["*"]``:
    any, for tests only).  ``token``: when given, every request must carry it (:func:`new_token`;
    the page's ``?token=`` sets a cookie for the rest), else 403.
    """
    from contextlib import asynccontextmanager

    from starlette.applications import Starlette
    from starlette.middleware import Middleware
    from starlette.responses import Response
    from starlette.routing import Route, WebSocketRoute

    static = resources.files("synxray.serve") / "static"
    files = {name: (static / name).read_bytes() for name in ("index.html", "sim.js", "sim.css")}
    types = {
        "html": "text/html; charset=utf-8",
        "js": "text/javascript; charset=utf-8",
        "css": "text/css; charset=utf-8",
    }
    renderer = _Renderer(sim)

    def page(name):
        async def endpoint(request):
            return Response(
                files[name],
                media_type=types[name.rsplit(".", 1)[1]],
                headers={
                    "Content-Security-Policy": _CSP,
                    "Cache-Control": "no-store",
                    "X-Content-Type-Options": "nosniff",
                },
            )

        return endpoint

    async def ws_endpoint(ws):
        if not _same_origin(ws):
            await ws.close(code=1008)
            return
        await ws.accept()
        session = _Session(ws, renderer)
        await session._send_text(sim.info())
        reader = asyncio.create_task(session.reader())
        render = asyncio.create_task(session.render_loop())
        try:
            await asyncio.wait({reader, render}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in (reader, render):
                t.cancel()
            await asyncio.gather(reader, render, return_exceptions=True)

    @asynccontextmanager
    async def lifespan(app):
        yield
        renderer.close()

    async def no_icon(request):
        return Response(status_code=204)

    routes = [
        Route("/", page("index.html")),
        Route("/sim.js", page("sim.js")),
        Route("/sim.css", page("sim.css")),
        Route("/favicon.ico", no_icon),
        WebSocketRoute("/ws", ws_endpoint),
    ]
    middleware = [Middleware(_HostAllowList, allowed=list(allowed_hosts))]
    if token is not None:
        middleware.append(Middleware(_TokenGate, token=token))
    return Starlette(routes=routes, lifespan=lifespan, middleware=middleware)


def bind_socket(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``(host, port)``; port 0 picks a free one (read it from ``getsockname``)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise OSError(
            f"cannot listen on {host}:{port}: {exc.strerror or exc}; choose another --port or --host"
        ) from None
    sock.listen(16)
    sock.set_inheritable(True)
    return sock


def reachable_address(bind_host: str) -> str:
    """An address other machines can use for a server bound to ``bind_host`` (for the URL it prints).

    ``bind_host`` itself unless it is a wildcard (``0.0.0.0``, ``::``); then the address of the
    interface this machine routes outwards through (no packet is sent), else the first
    non-loopback address of its host name, else the host name.
    """
    host = bind_host.strip("[]")
    if host not in _WILDCARD_BINDS:
        return host
    six = host == "::"
    probe = ("2001:db8::1", 9) if six else ("192.0.2.1", 9)  # documentation addresses: nothing is sent
    try:
        with socket.socket(socket.AF_INET6 if six else socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(probe)
            addr = s.getsockname()[0].split("%")[0]
        if addr and not addr.startswith("127.") and addr not in ("::1", "0.0.0.0", "::"):
            return addr
    except OSError:
        pass
    name = socket.gethostname()
    try:
        for ai in socket.getaddrinfo(name, None):
            a = ai[4][0].split("%")[0]
            if not a.startswith("127.") and a != "::1":
                return a
    except OSError:
        pass
    return name or "localhost"


class _Limits:
    """The shared state of a server's connection guards."""

    def __init__(self, idle_s: float, max_connections: int):
        self.idle_s, self.max_connections = float(idle_s), int(max_connections)
        self.open: set = set()
        self.refused = 0
        self._said = -1e9

    def note_refusal(self, now: float) -> None:
        self.refused += 1
        if now - self._said >= 60.0:  # one line a minute at most, however many are refused
            self._said = now
            print(
                f"synxray serve: {len(self.open)} connections open, the cap (--max-connections "
                f"{self.max_connections}); refusing new ones",
                file=sys.stderr,
                flush=True,
            )


class _TransportProxy:
    """The transport as the guarded protocol sees it: a protocol switch (the WebSocket upgrade) goes
    through the guard, so the guard keeps seeing every byte."""

    def __init__(self, transport, guard):
        self._transport, self._guard = transport, guard

    def set_protocol(self, protocol):
        self._guard._inner = protocol
        self._guard._http = False

    def get_protocol(self):
        return self._guard._inner

    def __getattr__(self, name):
        return getattr(self._transport, name)


class _Guard(asyncio.Protocol):
    """Wraps uvicorn's HTTP protocol (and, after an upgrade, its WebSocket protocol) for one connection.

    Closes the connection once nothing has been received for ``idle_s`` or, in HTTP, once a request
    head has been arriving for ``idle_s`` without its blank line (a client that trickles header bytes);
    refuses connections past ``max_connections`` with a 503.
    """

    def __init__(self, inner, limits: _Limits):
        self._inner, self._limits = inner, limits
        self._transport = None
        self._timer = None
        self._http = True
        self._tail = b""
        self._head_since = None
        self._last = 0.0

    def connection_made(self, transport):
        loop = asyncio.get_running_loop()
        lim = self._limits
        if len(lim.open) >= lim.max_connections:
            lim.note_refusal(loop.time())
            transport.write(b"HTTP/1.1 503 Service Unavailable\r\nConnection: close\r\nContent-Length: 0\r\n\r\n")
            transport.close()
            return
        lim.open.add(self)
        self._transport = transport
        self._loop = loop
        self._last = self._head_since = loop.time()
        self._inner.connection_made(_TransportProxy(transport, self))
        self._timer = loop.call_later(lim.idle_s, self._check)

    def _check(self):
        self._timer = None
        if self._transport is None or self._transport.is_closing():
            return
        now, idle = self._loop.time(), self._limits.idle_s
        due = self._last + idle
        if self._http and self._head_since is not None:
            due = min(due, self._head_since + idle)
        if now >= due:
            self._transport.close()  # the protocol's connection_lost follows and cleans up
            return
        self._timer = self._loop.call_later(due - now, self._check)

    def data_received(self, data):
        now = self._loop.time()
        self._last = now
        if self._http:
            if self._head_since is None:
                self._head_since = now  # the first byte of a new request head
            buf = self._tail + data
            crlf, lf = buf.rfind(b"\r\n\r\n"), buf.rfind(b"\n\n")  # h11 also takes bare LF lines
            end = max(crlf + 4 if crlf >= 0 else -1, lf + 2 if lf >= 0 else -1)
            if end >= 0:  # a head is complete; bytes after it start the next one
                rest = buf[end:]
                self._head_since = now if rest else None
                self._tail = rest[-3:]
            else:
                self._tail = buf[-3:]
        self._inner.data_received(data)

    def eof_received(self):
        return self._inner.eof_received() if self._transport is not None else None

    def connection_lost(self, exc):
        if self._transport is None:
            return  # refused at the cap: the inner protocol never saw the connection
        self._limits.open.discard(self)
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._inner.connection_lost(exc)

    def pause_writing(self):
        self._inner.pause_writing()

    def resume_writing(self):
        self._inner.resume_writing()


def make_server(app, *, graceful_s: int = 2, idle_s: float = IDLE_S, max_connections: int = MAX_CONNECTIONS):
    """A ``uvicorn.Server`` for ``app`` (quiet logs, WebSocket messages capped at :data:`WS_MAX_BYTES`).

    Run it with ``server.run(sockets=[bind_socket(host, port)])``; it stops
    on SIGINT/SIGTERM (or ``server.should_exit = True``), closing open
    connections within ``graceful_s`` seconds.  A connection idle for ``idle_s``
    seconds (or that long on one request head) is closed; WebSockets are pinged
    every ``idle_s / 3`` seconds so an open page is never idle; at most
    ``max_connections`` are open at once (see the module notes).
    """
    import uvicorn

    if not (idle_s > 0 and max_connections >= 1):
        raise ValueError(f"idle_s must be > 0 and max_connections >= 1, got {idle_s!r}, {max_connections!r}")
    config = uvicorn.Config(
        app,
        log_level="warning",
        ws="websockets-sansio",
        ws_max_size=WS_MAX_BYTES,
        ws_ping_interval=idle_s / 3.0,
        ws_ping_timeout=idle_s,
        timeout_keep_alive=max(1, min(5, int(idle_s))),
        timeout_graceful_shutdown=graceful_s,
        lifespan="on",
        access_log=False,
    )
    config.load()
    inner_cls, limits = config.http_protocol_class, _Limits(idle_s, max_connections)

    def guarded(**kw):
        return _Guard(inner_cls(**kw), limits)

    config.http_protocol_class = guarded
    server = uvicorn.Server(config)
    server.synxray_limits = limits  # for tests and status: open connections, refusals
    return server


@contextmanager
def serve_in_thread(
    sim: Simulator,
    host: str = "127.0.0.1",
    port: int = 0,
    *,
    timeout_s: float = 30.0,
    idle_s: float = IDLE_S,
    max_connections: int = MAX_CONNECTIONS,
    token: str | None = None,
):
    """Run the simulator's server on a background thread (notebooks, tests); yields ``"host:port"``.

    ``idle_s``, ``max_connections`` as in :func:`make_server`, ``token`` as in :func:`create_app`.
    The server stops (open connections closed) when the ``with`` block ends.
    """
    sock = bind_socket(host, port)
    server = make_server(create_app(sim, token=token), idle_s=idle_s, max_connections=max_connections)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="synxray-serve", daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + timeout_s
        while not server.started:
            if not thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"the simulator server did not start within {timeout_s:g} s")
            time.sleep(0.02)
        h, p = sock.getsockname()[:2]
        yield f"{h}:{p}"
    finally:
        server.should_exit = True
        thread.join(timeout_s)
        sock.close()
