"""The edge's management endpoint (``endpoints.stats_http``): one small aiohttp server in its own thread.

    GET /             the live map page (edge_server/static: plain HTML + JavaScript, no external resources)
    GET /ws           WebSocket: a snapshot on connect, then every delta, and the edge's status every second
    GET /stats        the daemon's counters as JSON (edge_server.stats)
    GET /metrics      Prometheus text format (edge_server.metrics)
    GET /map.geojson  the map now as GeoJSON (livemap.exports)

Read-only: nothing here writes to the map or the daemon. The map's main loop hands every applied delta to a
``MapFeed`` (a JSON-ready mirror of the map, exact from version 0 because the edge's map starts empty); the web
thread reads the mirror for snapshots and GeoJSON and forwards deltas to the page's sockets, so a browser never
touches the ZeroMQ sockets or the map itself. A page that falls behind (its send queue full) gets a fresh
snapshot instead of the deltas it missed. Connections are bounded (``web.max_connections``; the rest get 503)
and idle keep-alive connections are closed after ``web.idle_timeout_s``; an idle HTTP client costs no thread.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
from collections.abc import Callable
from pathlib import Path

from aiohttp import WSMsgType, web

from edge_server.metrics import CONTENT_TYPE, EdgeMetrics
from edge_server.stats import Stats
from livemap.classes import CLASS_NAMES
from livemap.exports import map_geojson, object_properties
from livemap.map import Delta, ObjectState

log = logging.getLogger("livemap.edge.web")

STATIC_DIR = Path(__file__).with_name("static")
STATUS_EVERY_S = 1.0
CLIENT_QUEUE = 256  # messages a page may fall behind by before it is sent a snapshot instead
START_TIMEOUT_S = 10.0


def _object_json(state: ObjectState, now_s: float) -> dict:
    return {**object_properties(state, now_s), "position_m": [round(float(v), 3) for v in state.position_m]}


class MapFeed:
    """The map as the page sees it: ``apply`` (the main loop) keeps a mirror and tells the listeners (the web
    thread); ``snapshot``/``states`` (any thread) read it."""

    def __init__(self, epoch: str):
        self.epoch = epoch
        self._lock = threading.Lock()
        self._objects: dict[int, ObjectState] = {}
        self.version, self.t_s = 0, 0.0
        self._listeners: list[Callable[[dict], None]] = []

    def subscribe(self, listener: Callable[[dict], None]) -> None:
        with self._lock:
            self._listeners.append(listener)

    def apply(self, delta: Delta) -> None:
        with self._lock:
            for obj_id in delta.removed:
                self._objects.pop(obj_id, None)
            for state in delta.changed:
                self._objects[state.id] = state
            self.version, self.t_s = delta.version, max(self.t_s, float(delta.t_s))
            listeners = list(self._listeners)
        if listeners:
            message = {"type": "delta", "version": delta.version, "t_s": delta.t_s,
                       "changed": [_object_json(s, delta.t_s) for s in delta.changed],
                       "removed": [int(i) for i in delta.removed]}
            for listener in listeners:
                listener(message)

    def states(self) -> tuple[int, float, list[ObjectState]]:
        with self._lock:
            return self.version, self.t_s, [self._objects[i] for i in sorted(self._objects)]

    def snapshot(self) -> dict:
        version, t_s, states = self.states()
        return {"type": "snapshot", "epoch": self.epoch, "version": version, "t_s": t_s,
                "objects": [_object_json(s, t_s) for s in states]}


def page_status(stats: dict) -> dict:
    """What the page shows beside the map: counters, and per vehicle what it reported and was told."""
    control = stats.get("control", {})
    vehicles = []
    for vid, v in stats["vehicles"].items():
        c = control.get(vid, {})
        report, decision = c.get("report") or {}, c.get("decision")
        vehicles.append({"id": vid, "alive": v["alive"], "frames": v["frames"], "applied": v["applied"],
                         "dropped": v["dropped"], "position_m": report.get("position_m"),
                         "heading_rad": report.get("heading_rad"), "radius_m": report.get("coverage_radius_m"),
                         "latency_ms": report.get("latency_ms_last"), "y_last": report.get("y_last"),
                         "x": decision["x"] if decision else None, "y": decision["y"] if decision else None})
    return {"type": "status", "queue_length": stats["queue_length"], "frames_received": stats["frames_received"],
            "frames_applied": stats["frames_applied"], "frames_dropped": stats["frames_dropped"],
            "messages_rejected": stats["messages_rejected"], "map_objects": stats["map"]["objects"],
            "map_version": stats["map"]["version"], "vehicles": vehicles}


class _Client:
    def __init__(self, ws: web.WebSocketResponse):
        self.ws = ws
        self.queue: asyncio.Queue = asyncio.Queue(CLIENT_QUEUE)
        self.behind = False


class ManagementServer:
    def __init__(self, host: str, port: int, stats: Stats, metrics: EdgeMetrics, feed: MapFeed,
                 max_connections: int = 64, idle_timeout_s: float = 15.0, origin: tuple | None = None,
                 tiles_url: str | None = None):
        self.host, self.port = host, port
        self.stats, self.metrics, self.feed = stats, metrics, feed
        self.max_connections, self.idle_timeout_s = max_connections, idle_timeout_s
        self.origin, self.tiles_url = origin, tiles_url
        self.address: tuple[str, int] | None = None
        self._open = 0
        self._clients: set[_Client] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner: web.AppRunner | None = None
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._serve, name="edge-web", daemon=True)
        feed.subscribe(self._on_delta)

    # ------------------------------------------------------------------ the daemon's side (main thread)

    def start(self) -> None:
        """Serve, or raise OSError (e.g. the port is taken) once the thread has tried to bind."""
        self._thread.start()
        if not self._started.wait(START_TIMEOUT_S):
            raise OSError(f"the management server did not start within {START_TIMEOUT_S:.0f} s")
        if self._error is not None:
            raise OSError(str(self._error))

    def stop(self) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            try:
                asyncio.run_coroutine_threadsafe(self._shutdown(), loop).result(5.0)
            except Exception as exc:  # noqa: BLE001 -- stopping must not fail the daemon's shutdown
                log.warning("management server did not stop cleanly: %s", exc)
            loop.call_soon_threadsafe(loop.stop)
        self._thread.join(5.0)

    def _on_delta(self, message: dict) -> None:
        loop = self._loop
        if loop is not None and self._clients:
            loop.call_soon_threadsafe(self._fan_out, message)

    # ------------------------------------------------------------------ the web thread

    def _serve(self) -> None:
        self._loop = loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(self._setup())
        except BaseException as exc:  # noqa: BLE001 -- reported to start()
            self._error = exc
            self._started.set()
            loop.close()
            return
        self._started.set()
        try:
            loop.run_forever()
        finally:
            loop.close()

    async def _setup(self) -> None:
        app = web.Application(middlewares=[self._limit], client_max_size=1024)
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._websocket)
        app.router.add_get("/stats", self._stats)
        app.router.add_get("/metrics", self._metrics)
        app.router.add_get("/map.geojson", self._geojson)
        app.router.add_static("/static/", STATIC_DIR, show_index=False, follow_symlinks=False)
        self._runner = web.AppRunner(app, access_log=None, keepalive_timeout=self.idle_timeout_s,
                                     handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port, backlog=self.max_connections)
        await site.start()
        self.address = self._runner.addresses[0][:2]
        self._status_task = asyncio.get_running_loop().create_task(self._status_loop())

    async def _shutdown(self) -> None:
        self._status_task.cancel()
        for client in list(self._clients):
            await client.ws.close()
        if self._runner is not None:
            await self._runner.cleanup()

    @web.middleware
    async def _limit(self, request: web.Request, handler):
        if self._open >= self.max_connections:
            self.stats.count("http_refused")
            return web.Response(status=503, text="too many connections\n")
        self._open += 1
        try:
            return await handler(request)
        finally:
            self._open -= 1

    async def _index(self, _request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC_DIR / "index.html")

    async def _stats(self, _request: web.Request) -> web.Response:
        return web.json_response(self.stats.as_dict())

    async def _metrics(self, _request: web.Request) -> web.Response:
        return web.Response(body=self.metrics.exposition(), headers={"Content-Type": CONTENT_TYPE})

    async def _geojson(self, _request: web.Request) -> web.Response:
        version, t_s, states = self.feed.states()
        body = map_geojson(states, self.origin, t_s, version)
        return web.json_response(body, content_type="application/geo+json")

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        ws = web.WebSocketResponse(heartbeat=self.idle_timeout_s, max_msg_size=1024)
        await ws.prepare(request)
        client = _Client(ws)
        self._clients.add(client)
        self.stats.count("web_clients_connected")
        sender = asyncio.get_running_loop().create_task(self._send_loop(client))
        try:
            await ws.send_json({"type": "hello", "epoch": self.feed.epoch, "classes": list(CLASS_NAMES),
                                "origin_wgs84": list(self.origin) if self.origin else None,
                                "tiles_url": self.tiles_url})
            client.queue.put_nowait(self.feed.snapshot())
            client.queue.put_nowait(page_status(self.stats.as_dict()))
            async for msg in ws:  # the page asks for a snapshot after a gap; nothing else is read
                if msg.type == WSMsgType.TEXT and _wants_snapshot(msg.data):
                    self._enqueue(client, self.feed.snapshot())
        finally:
            sender.cancel()
            self._clients.discard(client)
        return ws

    def _enqueue(self, client: _Client, message: dict) -> None:
        try:
            client.queue.put_nowait(message)
        except asyncio.QueueFull:  # the page fell behind: what it missed is replaced by the map as it is now
            while not client.queue.empty():
                client.queue.get_nowait()
            client.queue.put_nowait(self.feed.snapshot())
            self.stats.count("web_snapshots_after_overflow")

    def _fan_out(self, message: dict) -> None:
        for client in list(self._clients):
            self._enqueue(client, message)

    async def _send_loop(self, client: _Client) -> None:
        try:
            while True:
                await client.ws.send_str(json.dumps(await client.queue.get()))
        except (ConnectionError, RuntimeError, asyncio.CancelledError):
            pass  # the page went away; the handler's finally forgets it

    async def _status_loop(self) -> None:
        while True:
            await asyncio.sleep(STATUS_EVERY_S)
            if self._clients:
                status = page_status(self.stats.as_dict())
                self._fan_out(status)


def _wants_snapshot(text: str) -> bool:
    try:
        return json.loads(text).get("type") == "snapshot"
    except (ValueError, AttributeError):
        return False
