"""The monitor's web dashboard: a small aiohttp server, every asset served from ``ground/web/``.

* ``GET /``: the page; ``GET /static/NAME``: its script and style (nothing from a CDN).
* ``GET /ws``: a WebSocket on which the server pushes one snapshot (JSON) ``push_hz`` times a second.
  The snapshot is built and serialized once per push, whatever the number of pages open.
* ``GET /api/snapshot``: the same JSON, once (for scripts).
* ``POST /api/action``: ``{"action": "hold"|"land", "system_id": 1}`` or
  ``{"action": "goal", "id": "ownship-0", "goal_ned_m": [N, E, D]}``; the page asks for confirmation.
  Bad requests are answered 400 with the reason, and counted.

Other web pages open in the operator's browser must not act or read: actions need
``Content-Type: application/json`` (a cross-site form cannot send it without a preflight, which is
never answered), a browser's ``Origin`` must be this server, and the ``Host`` must be a name this
server answers to (against DNS rebinding).

Bound off the loopback, anyone on that network reaches the page: the views stay open, but an action
needs the operator token (``Authorization: Bearer TOKEN``), printed at start in the page's address
(``/#token=...``: a fragment, never sent to a server or logged) or read from ``--token-file``.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import logging
import secrets
import threading
from pathlib import Path

from aiohttp import WSMsgType, web

log = logging.getLogger(__name__)
WEB_DIR = Path(__file__).resolve().parent / "web"
ASSETS = {"app.js": "text/javascript", "style.css": "text/css"}
MAX_REQUEST_BYTES = 4096


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def allowed_hosts(host: str) -> set[str] | None:
    """The Host names to accept: loopback names for a loopback server; None (any) for one bound to
    a network address, which the log warns about."""
    if host in ("0.0.0.0", "::", ""):
        return None
    return {host, "127.0.0.1", "localhost", "::1"}


def operator_token(host: str, token_file: str | None) -> str | None:
    """The token operator actions need: the file's first line, else a new one off the loopback,
    else none. Raises ValueError for a file that cannot serve as one."""
    if token_file is None:
        return None if is_loopback(host) else secrets.token_urlsafe(24)
    try:
        lines = Path(token_file).read_text().split()
    except OSError as e:
        raise ValueError(f"--token-file {token_file}: {e.strerror}") from None
    if not lines or len(lines[0]) < 16:
        raise ValueError(f"--token-file {token_file}: the token (its first word) must be at least 16 characters")
    return lines[0]


def make_app(monitor, hosts: set[str] | None = None, token: str | None = None) -> web.Application:
    clients: set[web.WebSocketResponse] = set()
    stats = {"bad_requests": 0, "refused": 0}

    def foreign(request) -> str | None:
        """Why a request comes from somewhere it must not, or None."""
        name = (request.host or "").rsplit(":", 1)[0].strip("[]") if request.host else ""
        if hosts is not None and name not in hosts:
            return f"Host {request.host!r} is not this server"
        origin = request.headers.get("Origin")
        if origin is not None and origin != f"{request.scheme}://{request.host}":
            return f"Origin {origin!r} is not this server"
        return None

    def refuse(why: str):
        stats["refused"] += 1
        log.warning("refused a request: %s", why)
        return web.json_response({"ok": False, "error": why}, status=403)

    async def index(_request):
        return web.FileResponse(WEB_DIR / "index.html", headers={"Cache-Control": "no-store"})

    async def static(request):
        name = request.match_info["name"]
        if name not in ASSETS:
            raise web.HTTPNotFound()
        return web.FileResponse(WEB_DIR / name, headers={"Content-Type": ASSETS[name], "Cache-Control": "no-store"})

    def snapshot_json() -> str:
        snap = monitor.snapshot()
        snap["counters"]["http"] = {"bad_requests": stats["bad_requests"], "refused": stats["refused"],
                                    "clients": len(clients)}
        return json.dumps(snap, separators=(",", ":"), allow_nan=False)  # the page's JSON.parse has no NaN

    async def favicon(_request):
        return web.Response(status=204)

    async def snapshot(request):
        if why := foreign(request):
            return refuse(why)
        return web.Response(text=await asyncio.to_thread(snapshot_json), content_type="application/json")

    async def websocket(request):
        if why := foreign(request):
            return refuse(why)
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=MAX_REQUEST_BYTES)
        await ws.prepare(request)
        clients.add(ws)
        try:
            async for msg in ws:  # the page only listens; anything it sends is ignored
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            clients.discard(ws)
        return ws

    def authorized(request) -> bool:
        if token is None:
            return True
        given = request.headers.get("Authorization", "")
        return given.startswith("Bearer ") and hmac.compare_digest(given[7:].encode(), token.encode())

    async def action(request):
        if why := foreign(request):
            return refuse(why)
        if not authorized(request):
            return refuse("operator actions need the operator token (printed when the monitor started)")
        if request.content_type != "application/json":
            return refuse("actions need Content-Type: application/json")
        try:
            if request.content_length is not None and request.content_length > MAX_REQUEST_BYTES:
                raise ValueError("request too large")
            body = json.loads(await request.text())
            if not isinstance(body, dict):
                raise ValueError("the request must be a JSON object")
            unknown = set(body) - {"action", "system_id", "id", "goal_ned_m"}
            if unknown:
                raise ValueError(f"unknown fields {sorted(unknown)}")
            result = await asyncio.to_thread(monitor.act, body.get("action"), body.get("system_id"),
                                             body.get("id"), body.get("goal_ned_m"))
        except (ValueError, TypeError) as e:  # json.JSONDecodeError is a ValueError
            stats["bad_requests"] += 1
            return web.json_response({"ok": False, "error": str(e)}, status=400)
        return web.json_response(result)

    async def send(ws, text: str, timeout_s: float) -> None:
        try:
            await asyncio.wait_for(ws.send_str(text), timeout_s)
        except (TimeoutError, ConnectionError, RuntimeError):  # a stalled or gone page: dropped
            clients.discard(ws)
            asyncio.ensure_future(ws.close())  # not awaited: a stalled page must not stall the others

    async def push_loop(_app):
        period = 1.0 / monitor.cfg.push_hz
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            next_t += period
            if clients:
                try:  # built off the event loop: many aircraft must not stall the server
                    text = await asyncio.to_thread(snapshot_json)
                    await asyncio.gather(*(send(ws, text, 1.0) for ws in list(clients) if not ws.closed))
                except Exception:  # noqa: BLE001 - one bad push must not end the pushing
                    log.exception("dashboard push failed")
            await asyncio.sleep(max(0.0, next_t - loop.time()))
            if loop.time() - next_t > period:  # fell behind (a slow machine): skip, don't burst
                next_t = loop.time()

    async def start_push(app):
        app["push"] = asyncio.create_task(push_loop(app))

    async def stop_push(app):
        app["push"].cancel()
        for ws in list(clients):
            await ws.close()

    app = web.Application(client_max_size=MAX_REQUEST_BYTES)
    app.add_routes([web.get("/", index), web.get("/static/{name}", static), web.get("/favicon.ico", favicon),
                    web.get("/ws", websocket), web.get("/api/snapshot", snapshot), web.post("/api/action", action)])
    app.on_startup.append(start_push)
    app.on_shutdown.append(stop_push)
    return app


def serve(monitor, host: str, port: int, stop: threading.Event, token: str | None = None) -> int:
    """Serve until ``stop`` is set; 0 on a clean stop, 1 if the address cannot be bound. ``token``:
    what operator actions need (None: nothing beyond the checks above)."""

    async def run() -> int:
        runner = web.AppRunner(make_app(monitor, allowed_hosts(host), token), handle_signals=False, access_log=None)
        await runner.setup()
        try:
            site = web.TCPSite(runner, host, port)
            await site.start()
        except OSError as e:
            log.error("cannot serve the dashboard on %s:%d: %s", host, port, e.strerror)
            await runner.cleanup()
            return 1
        bound = runner.addresses[0][1] if runner.addresses else port
        where = "this machine only" if is_loopback(host) else \
            "REACHABLE FROM THE NETWORK: views open, operator actions with the token"
        log.info("dashboard on http://%s:%d/ (%s)", host, bound, where)
        if token is not None:  # the operator's address, the token in its fragment
            print(f"operator: http://{host}:{bound}/#token={token}", flush=True)
        try:
            ticks = 0
            while not stop.is_set():
                await asyncio.sleep(0.1)
                ticks += 1
                if ticks % 10 == 0:  # the recording, even when nothing new arrives: lose at most a second
                    monitor.flush()
        finally:
            await runner.cleanup()
        return 0

    return asyncio.run(run())
