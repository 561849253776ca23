"""The console service process: an aiohttp web server on the robot computer that serves the page
(``static/``) and one WebSocket per viewer (``/ws``), bridged to the bus by ``bridge.Console``.

Any number of viewers watch; one holds control at a time (``take_control``); STOP works for
everyone. The page's microphone (push-to-talk) needs https or localhost (``tls_cert``,
``tls_key``): browsers give a page a microphone only in a secure context.
"""

from __future__ import annotations

import asyncio
import json
import logging
import ssl
import uuid
from pathlib import Path

from aiohttp import WSMsgType, web

from common.errors import ConfigError
from common.runtime.service import Service
from services.console.bridge import Console, Viewer, ViewerError, dumps
from services.console.config import ConsoleSettings
from services.console.protocol import Error

log = logging.getLogger("mobigrasp.console")

STATIC = Path(__file__).parent / "static"
MAX_MESSAGE_BYTES = 1 << 20
"""A viewer's message larger than this closes its socket (a stroke or a second of audio is far less)."""


class ConsoleService(Service[ConsoleSettings]):
    """Operator console: the robot in a browser."""

    name = "console"
    settings_type = ConsoleSettings

    async def run(self) -> None:
        s = self.settings
        self.console = Console(self.bus, s, self.clock.now_ns, self.tasks)
        app = web.Application(client_max_size=MAX_MESSAGE_BYTES)
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._socket)
        app.router.add_static("/static", STATIC, show_index=False)
        runner = web.AppRunner(app, access_log=None)
        await runner.setup()
        self.resources.push_async_callback(runner.cleanup)
        tls = None
        if (s.tls_cert is None) != (s.tls_key is None):
            raise ConfigError("tls_cert and tls_key go together")
        if s.tls_cert is not None:
            tls = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
            try:
                tls.load_cert_chain(s.tls_cert, s.tls_key)
            except (OSError, ssl.SSLError) as exc:
                raise ConfigError(f"tls_cert/tls_key: {exc}") from exc
        site = web.TCPSite(runner, s.http_host, s.http_port, ssl_context=tls)
        try:
            await site.start()
        except OSError as exc:  # the port is taken: say so in the heartbeat, the robot runs on without a console
            self.set_health("fault", f"cannot listen on {s.http_host}:{s.http_port}: {exc.strerror or exc}")
            log.error("console not served", extra={"host": s.http_host, "port": s.http_port, "reason": str(exc)})
            return
        port = site.port  # the real (bound) port when http_port is 0
        self.url = f"{'https' if tls else 'http'}://{s.http_host}:{port}/"
        log.info("console serving", extra={"url": self.url})
        for name, stream in (("video", self.console.video), ("tracks", self.console.tracks), ("health", self.console.heartbeats),
                             ("voice", self.console.voice), ("maps", self.console.maps)):
            self.tasks.create_task(stream(), name=name)
        self.set_health("ready", f"serving {self.url}")

    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html")

    async def _socket(self, request: web.Request) -> web.StreamResponse:
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=MAX_MESSAGE_BYTES)
        await ws.prepare(request)
        viewer = Viewer(id=uuid.uuid4().hex[:8], send_json=lambda m: ws.send_str(dumps(m)), send_bytes=ws.send_bytes,
                        queue=asyncio.Queue(maxsize=self.settings.viewer_queue))
        pump = asyncio.create_task(viewer.pump())
        self.console.join(viewer)
        log.info("viewer joined", extra={"viewer": viewer.id, "remote": request.remote, "viewers": len(self.console.viewers)})
        try:
            async for msg in ws:
                try:
                    if msg.type == WSMsgType.TEXT:
                        try:
                            message = json.loads(msg.data)
                        except json.JSONDecodeError as exc:
                            raise ViewerError(f"not JSON: {exc}") from None
                        if not isinstance(message, dict):
                            raise ViewerError("a message is a JSON object with a type")
                        await self.console.handle(viewer, message)
                    elif msg.type == WSMsgType.BINARY:
                        self.console.audio(viewer, msg.data)
                except ViewerError as exc:
                    viewer.put(Error(message=str(exc)))
        except ConnectionResetError:
            pass
        finally:
            self.console.leave(viewer.id)
            pump.cancel()
            log.info("viewer left", extra={"viewer": viewer.id, "viewers": len(self.console.viewers), "dropped": viewer.dropped})
        return ws
