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

Safety: the page can name no file (the CT is fixed when the server starts);
requests under a host name other than the loopback names (or the address
the server was started on) are refused, and so are WebSocket connections
from another origin (a web page elsewhere trying to reach this local
server); requests are capped at
:data:`synxray.serve.request.MAX_MESSAGE_BYTES` (answered with an error) and
the WebSocket layer closes a connection on messages over 1 MiB.
"""

from __future__ import annotations

import asyncio
import json
import socket
import sys
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from importlib import resources
from urllib.parse import urlsplit

from synxray.serve.request import RequestError, parse_request
from synxray.serve.simulator import Simulator

__all__ = ["create_app", "make_server", "bind_socket", "serve_in_thread", "WS_MAX_BYTES", "LOOPBACK_HOSTS"]

#: Transport-level cap (the WebSocket layer closes the connection above it).
WS_MAX_BYTES = 1 << 20
_CSP = ("default-src 'self'; img-src 'self' blob: data:; connect-src 'self'; style-src 'self'; "
        "script-src 'self'; object-src 'none'; frame-ancestors 'none'; base-uri 'none'")


class _Renderer:
    """The server's one render thread, shared by every connection."""

    def __init__(self, sim: Simulator):
        self.sim = sim
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="synxray-render")

    async def render(self, req, extra) -> bytes:
        return await asyncio.get_running_loop().run_in_executor(self._pool, self.sim.render, req, extra)

    def close(self):
        self._pool.shutdown(wait=True, cancel_futures=True)


class _Session:
    """One page's connection: a reader filling a one-slot mailbox, a renderer emptying it."""

    def __init__(self, ws, renderer: _Renderer):
        self.ws, self.renderer, self.sim = ws, renderer, renderer.sim
        self.pending = None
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
                req = parse_request(text if text is not None else msg.get("bytes") or b"", self.sim.limits,
                                    self.sim.defaults)
            except RequestError as exc:
                await self.error(str(exc), exc.request_id)
                continue
            if self.pending is not None:
                self.dropped += 1  # superseded before it was rendered
            self.pending = req
            self.wake.set()

    async def render_loop(self):
        while True:
            await self.wake.wait()
            self.wake.clear()
            req, self.pending = self.pending, None
            if req is None:
                continue
            try:
                frame = await self.renderer.render(req, {"dropped": self.dropped})
            except (ValueError, TypeError) as exc:  # e.g. a geometry the projector refuses
                await self.error(f"cannot render this view: {exc}", req.id)
                continue
            except Exception as exc:  # noqa: BLE001 -- a failed render must not end the session
                traceback.print_exc(file=sys.stderr)
                await self.error(f"render failed ({type(exc).__name__}: {exc}); see the server's log", req.id)
                continue
            async with self._send_lock:
                await self.ws.send_bytes(frame)


def _same_origin(ws) -> bool:
    origin = ws.headers.get("origin")
    if origin is None:
        return True  # not a browser page (scripts, tests)
    return urlsplit(origin).netloc == ws.headers.get("host", "")


#: Host names the app answers to by default (a page reached under any other name, e.g. through
#: DNS rebinding of an attacker's domain to 127.0.0.1, gets 400).
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


def create_app(sim: Simulator, allowed_hosts=LOOPBACK_HOSTS):
    """The Starlette app serving the page, its static files and the ``/ws`` WebSocket for ``sim``.

    ``allowed_hosts``: the names the ``Host`` header may carry (``["*"]``: any).
    """
    from contextlib import asynccontextmanager

    from starlette.applications import Starlette
    from starlette.middleware import Middleware
    from starlette.middleware.trustedhost import TrustedHostMiddleware
    from starlette.responses import Response
    from starlette.routing import Route, WebSocketRoute

    static = resources.files("synxray.serve") / "static"
    files = {name: (static / name).read_bytes() for name in ("index.html", "sim.js", "sim.css")}
    types = {"html": "text/html; charset=utf-8", "js": "text/javascript; charset=utf-8",
             "css": "text/css; charset=utf-8"}
    renderer = _Renderer(sim)

    def page(name):
        async def endpoint(request):
            return Response(files[name], media_type=types[name.rsplit(".", 1)[1]],
                            headers={"Content-Security-Policy": _CSP, "Cache-Control": "no-store",
                                     "X-Content-Type-Options": "nosniff"})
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

    routes = [Route("/", page("index.html")), Route("/sim.js", page("sim.js")), Route("/sim.css", page("sim.css")),
              Route("/favicon.ico", no_icon), WebSocketRoute("/ws", ws_endpoint)]
    return Starlette(routes=routes, lifespan=lifespan,
                     middleware=[Middleware(TrustedHostMiddleware, allowed_hosts=list(allowed_hosts))])


def bind_socket(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``(host, port)``; port 0 picks a free one (read it from ``getsockname``)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise OSError(f"cannot listen on {host}:{port}: {exc.strerror or exc}; choose another --port or --host") \
            from None
    sock.listen(16)
    sock.set_inheritable(True)
    return sock


def make_server(app, *, graceful_s: int = 2):
    """A ``uvicorn.Server`` for ``app`` (quiet logs, WebSocket messages capped at :data:`WS_MAX_BYTES`).

    Run it with ``server.run(sockets=[bind_socket(host, port)])``; it stops
    on SIGINT/SIGTERM (or ``server.should_exit = True``), closing open
    connections within ``graceful_s`` seconds.
    """
    import uvicorn

    config = uvicorn.Config(app, log_level="warning", ws="websockets-sansio", ws_max_size=WS_MAX_BYTES,
                            ws_ping_interval=None, timeout_graceful_shutdown=graceful_s, lifespan="on",
                            access_log=False)
    return uvicorn.Server(config)


@contextmanager
def serve_in_thread(sim: Simulator, host: str = "127.0.0.1", port: int = 0, *, timeout_s: float = 30.0):
    """Run the simulator's server on a background thread (notebooks, tests); yields ``"host:port"``.

    The server stops (open connections closed) when the ``with`` block ends.
    """
    sock = bind_socket(host, port)
    server = make_server(create_app(sim))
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
