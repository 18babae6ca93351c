"""The station's web server: one page, its files, and a websocket per page (aiohttp).

The server runs its own asyncio loop in a thread of its own, so that the node's tick loop
never waits on a page: the node hands over the newest view (:meth:`StationServer.publish`,
a lock and a wake-up call, no I/O) and reads the newest input through the callback's
store; each page is sent only the newest view when it is ready for one (a slow page skips
views, it never queues them).

Access: bound to loopback there is no token, and only requests for a loopback host are
served (a ``Host:`` of another name is refused: a web page elsewhere cannot reach the
station through DNS rebinding); exposed (``--host``), every request must carry the per-run
token, as ``?token=…`` (the page's first request, which sets a cookie for the others) or
that cookie. A websocket from another origin than the page's is refused.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import threading
import time
from collections.abc import Callable
from importlib import resources
from pathlib import Path

from aiohttp import WSMsgType, web

from operator_side.station.config import is_loopback, page_url

COOKIE = "srpt_station_token"
STATIC_FILES = ("index.html", "station.js", "autopilot.js")
_TYPES = {".html": "text/html", ".js": "text/javascript"}


async def _no_framing(request: web.Request, response: web.StreamResponse) -> None:
    """No page of another site may frame the station's (keys typed into a frame would
    drive the car): every response says so, for old browsers and new."""
    response.headers["X-Frame-Options"] = "DENY"
    response.headers["Content-Security-Policy"] = "frame-ancestors 'none'"


class StationServer:
    """aiohttp in a thread: ``/`` the page, ``/static/*`` its scripts, ``/ws`` the link.

    ``on_input(obj, rx_monotonic_s)`` is called in the server's thread for every JSON
    object a page sends with ``"type": "input"`` (the driving page's only: the newest
    page to connect drives, the others watch); ``hello()`` gives the first message of
    every connection.
    """

    def __init__(self, host: str, port: int, token: str,
                 on_input: Callable[[dict, float], None], hello: Callable[[], dict]):
        self.host, self.port, self.token = host, port, token
        self.on_input, self.hello = on_input, hello
        self._lock = threading.Lock()
        self._view_text = ""
        self._version = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner: web.AppRunner | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._clients: list[_Client] = []
        self.connections = 0
        self.refused = 0
        self.bad_messages = 0
        root = resources.files("operator_side.station").joinpath("static")
        self._files = {name: root.joinpath(name).read_bytes() for name in STATIC_FILES}

    # -- life ------------------------------------------------------------------------------
    def start(self, timeout_s: float = 10.0) -> None:
        """Bind and serve (``OSError`` if the port is taken); returns once listening."""
        self._thread = threading.Thread(target=self._run, name="station-web", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError(f"station web server did not start in {timeout_s:g} s")
        if isinstance(self._error, OSError):  # the port is taken, the address not ours
            raise ValueError(f"station: cannot serve on {self.host}:{self.port}: "
                             f"{self._error.strerror or self._error} (--port 0 takes a free "
                             "port)") from self._error
        if self._error is not None:
            raise self._error

    @property
    def url(self) -> str:
        """The page's address (with the token when there is one)."""
        return page_url(self.host, self.port, self.token)

    def _run(self) -> None:
        loop = self._loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(self._serve())
        except BaseException as exc:  # reported to start()
            self._error = exc
            self._ready.set()
            loop.close()
            return
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            loop.run_until_complete(self._shutdown())
            loop.close()

    async def _serve(self) -> None:
        app = web.Application(middlewares=[self._guard])
        app.on_response_prepare.append(_no_framing)
        app.router.add_get("/", self._index)
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/ws", self._ws)
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        await site.start()
        sock = site._server.sockets[0]  # the port actually bound (0 = any free port)
        self.port = sock.getsockname()[1]

    async def _shutdown(self) -> None:
        for c in list(self._clients):
            await c.ws.close()
        if self._runner is not None:
            await self._runner.cleanup()

    def close(self) -> None:
        loop, thread = self._loop, self._thread
        if loop is not None and thread is not None and thread.is_alive():
            loop.call_soon_threadsafe(loop.stop)
            thread.join(10.0)

    # -- from the node's thread ------------------------------------------------------------
    def publish(self, view: dict) -> None:
        """Offer the newest view to the pages (never blocks on them)."""
        text = json.dumps(view, separators=(",", ":"), allow_nan=False)
        with self._lock:
            self._view_text = text
            self._version += 1
        loop = self._loop
        if loop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(self._wake_all)
            except RuntimeError:  # the loop closed meanwhile
                pass

    def _wake_all(self) -> None:
        for c in self._clients:
            c.wake.set()

    def drop_clients(self) -> None:
        """Close every page's websocket now (a network blip, for tests)."""
        loop = self._loop
        if loop is not None:
            async def drop():
                for c in list(self._clients):
                    await c.ws.close(code=1012, message=b"dropped")
            asyncio.run_coroutine_threadsafe(drop(), loop).result(5.0)

    # -- handlers --------------------------------------------------------------------------
    def _authorised(self, request: web.Request) -> bool:
        if not self.token:
            return True
        given = request.query.get("token") or request.cookies.get(COOKIE, "")
        return hmac.compare_digest(given.encode(), self.token.encode())

    @web.middleware
    async def _guard(self, request: web.Request, handler):
        if not self.token and not is_loopback(request.url.host or ""):
            self.refused += 1
            return web.Response(status=403, text=f"srpt station: served on loopback, it "
                                f"answers only for 127.0.0.1 or localhost, not "
                                f"{request.host!r} (--host exposes it, with a token)\n")
        if not self._authorised(request):
            self.refused += 1
            return web.Response(status=403, text="srpt station: this page needs the access "
                                "token printed when the station started (?token=...)\n")
        return await handler(request)

    async def _index(self, request: web.Request) -> web.Response:
        resp = web.Response(body=self._files["index.html"], content_type="text/html",
                            headers={"Cache-Control": "no-store"})
        if self.token and request.query.get("token"):
            resp.set_cookie(COOKIE, self.token, httponly=True, samesite="Strict")
        return resp

    async def _static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in self._files:
            raise web.HTTPNotFound()
        return web.Response(body=self._files[name], content_type=_TYPES[Path(name).suffix],
                            headers={"Cache-Control": "no-store"})

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        origin = request.headers.get("Origin")
        if origin is not None and origin.split("://", 1)[-1] != request.host:
            self.refused += 1
            raise web.HTTPForbidden(text="srpt station: websocket from another origin\n")
        ws = web.WebSocketResponse(heartbeat=None, max_msg_size=1 << 16)
        await ws.prepare(request)
        client = _Client(ws)
        self._clients.append(client)
        self.connections += 1
        await ws.send_str(json.dumps({"type": "hello", **self.hello()}))  # before any view
        sender = asyncio.ensure_future(self._send_views(client))
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                t_rx = time.monotonic()
                try:
                    obj = json.loads(msg.data)
                    kind = obj.get("type") if isinstance(obj, dict) else None
                except (ValueError, RecursionError):  # (nested 5000 deep in 10 kB)
                    kind = None
                if kind == "input":
                    if client is self._clients[-1]:  # the newest page drives
                        self.on_input(obj, t_rx)
                elif kind == "ping":
                    await ws.send_str(json.dumps({"type": "pong", "t": obj.get("t")}))
                else:
                    self.bad_messages += 1
        finally:
            sender.cancel()
            self._clients.remove(client)
        return ws

    async def _send_views(self, client: _Client) -> None:
        try:
            await self._send_loop(client)
        except (ConnectionError, RuntimeError):  # the page went away mid-send
            pass

    async def _send_loop(self, client: _Client) -> None:
        sent = 0
        while not client.ws.closed:
            with self._lock:
                version, text = self._version, self._view_text
            if version != sent and text:
                sent = version
                await client.ws.send_str(text)  # waits for this page only
                continue
            await client.wake.wait()
            client.wake.clear()


class _Client:
    def __init__(self, ws: web.WebSocketResponse):
        self.ws = ws
        self.wake = asyncio.Event()
