"""The console service process: an aiohttp web server on the robot computer that serves the page
(``static/``) and one WebSocket per viewer (``/ws``), bridged to the bus by ``bridge.Console``.

Any number of viewers watch; one holds control at a time (``take_control``); STOP works for
everyone. The page's microphone (push-to-talk) needs https or localhost (``tls_cert``,
``tls_key``): browsers give a page a microphone only in a secure context.

Who may connect and what they may do: ``auth.py`` (pairing codes, sessions, roles, the Origin
allow-list, rate limits).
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
from services.console import auth
from services.console.bridge import Console, Viewer, ViewerError, dumps
from services.console.config import ConsoleSettings
from services.console.protocol import Error

log = logging.getLogger("mobigrasp.console")

STATIC = Path(__file__).parent / "static"
LOOPBACK = ("127.0.0.1", "localhost", "::1")
NO_STORE = {"Cache-Control": "no-store"}
MAX_MESSAGE_BYTES = 1 << 20
"""A viewer's message larger than this closes its socket (a stroke or a second of audio is far less)."""


class ConsoleService(Service[ConsoleSettings]):
    """Operator console: the robot in a browser."""

    name = "console"
    settings_type = ConsoleSettings

    async def run(self) -> None:
        s = self.settings
        if s.auth == "none" and s.http_host not in LOOPBACK:
            raise ConfigError(f"auth=none on http_host={s.http_host}: anyone on the network would operate the robot; use auth=pairing")
        for name in ("operator_code", "viewer_code"):
            code = getattr(s, name)
            if code and (len(code) < 8 or code.strip().lower() != code):
                raise ConfigError(f"{name}: at least 8 characters, lower case, no spaces")
        codes = {"operator": s.operator_code or auth.new_code(), "viewer": s.viewer_code or auth.new_code()}
        if codes["operator"] == codes["viewer"]:
            raise ConfigError("operator_code and viewer_code must differ")
        self.auth = auth.Auth(codes["operator"], codes["viewer"], s.session_ttl_s)
        self._local: auth.Session | None = None
        self.console = Console(self.bus, s, self.clock.now_ns, self.tasks)
        app = web.Application(client_max_size=MAX_MESSAGE_BYTES)
        app.router.add_get("/", self._index)
        app.router.add_get("/login", self._login_page)
        app.router.add_post("/login", self._login)
        app.router.add_post("/logout", self._logout)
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
        scheme = "https" if tls else "http"
        self.secure_cookie = tls is not None
        self.url = f"{scheme}://{s.http_host}:{port}/"
        self.origins = auth.allowed_origins(scheme, s.http_host, port, s.allowed_origins)
        if s.auth == "pairing":
            codes_file = s.state_dir / f"{self.bus.robot}.codes"
            auth.write_codes(codes_file, codes, self.url)
            log.warning("console pairing codes (log in at %slogin): operator %s, viewer %s; also in %s", self.url,
                        codes["operator"], codes["viewer"], codes_file)
        log.info("console serving", extra={"url": self.url, "auth": s.auth})
        for name, stream in (("video", self.console.video), ("tracks", self.console.tracks), ("health", self.console.heartbeats),
                             ("voice", self.console.voice), ("maps", self.console.maps)):
            self.tasks.create_task(stream(), name=name)
        self.set_health("ready", f"serving {self.url}")

    # ------------------------------------------------------------------------------- login
    def _session(self, request: web.Request) -> auth.Session | None:
        if self.settings.auth == "none":  # loopback only; one session for all, so one prompt limit for all
            if self._local is None:
                self._local = auth.Session(role="operator", expires=float("inf"), name="local")
            return self._local
        return self.auth.session(request.cookies.get(auth.COOKIE))

    async def _index(self, request: web.Request) -> web.StreamResponse:
        if self._session(request) is None:
            raise web.HTTPSeeOther("/login")
        return web.FileResponse(STATIC / "index.html", headers=NO_STORE)

    async def _login_page(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "login.html", headers=NO_STORE)

    async def _login(self, request: web.Request) -> web.StreamResponse:
        if request.headers.get("Origin") is not None and not auth.origin_ok(request.headers.get("Origin"), self.origins):
            log.warning("login refused: foreign origin", extra={"origin": request.headers.get("Origin"), "remote": request.remote})
            raise web.HTTPForbidden(text=f"a page from {request.headers.get('Origin')} may not log in here; if that is this console "
                                         "under another name, add it to the console's allowed_origins setting")
        form = await request.post()
        code = form.get("code")
        try:
            made = self.auth.login(code if isinstance(code, str) else "", request.remote or "?")
        except auth.LoginThrottled:
            log.warning("login throttled", extra={"remote": request.remote})
            raise web.HTTPTooManyRequests(text="too many login attempts: wait a minute") from None
        if made is None:
            log.warning("login refused: wrong code", extra={"remote": request.remote})
            page = (STATIC / "login.html").read_text().replace("<!--message-->", '<p id="wrong" class="bad">Wrong code.</p>')
            return web.Response(status=401, text=page, content_type="text/html", headers=NO_STORE)
        token, session = made
        log.info("logged in", extra={"who": session.name, "role": session.role, "remote": request.remote})
        response = web.HTTPSeeOther("/")
        response.set_cookie(auth.COOKIE, token, httponly=True, samesite="Strict", secure=self.secure_cookie, path="/",
                            max_age=int(self.settings.session_ttl_s))
        raise response

    async def _logout(self, request: web.Request) -> web.StreamResponse:
        self.auth.logout(request.cookies.get(auth.COOKIE))
        response = web.HTTPSeeOther("/login")
        response.del_cookie(auth.COOKIE, path="/")
        raise response

    # ------------------------------------------------------------------------------- viewers
    async def _socket(self, request: web.Request) -> web.StreamResponse:
        origin = request.headers.get("Origin")
        if not auth.origin_ok(origin, self.origins):
            log.warning("viewer refused: foreign origin", extra={"origin": origin, "remote": request.remote})
            raise web.HTTPForbidden(text=f"origin {origin} may not open the console's socket (the console's allowed_origins setting)")
        session = self._session(request)
        if session is None:
            raise web.HTTPUnauthorized(text="log in first (/login)")
        if len(self.console.viewers) >= self.settings.max_viewers:
            log.warning("viewer refused: too many viewers", extra={"viewers": len(self.console.viewers), "remote": request.remote})
            raise web.HTTPServiceUnavailable(text=f"{self.settings.max_viewers} viewers are connected already")
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=MAX_MESSAGE_BYTES)
        await ws.prepare(request)
        viewer = Viewer(id=uuid.uuid4().hex[:8], send_json=lambda m: ws.send_str(dumps(m)), send_bytes=ws.send_bytes,
                        queue=asyncio.Queue(maxsize=self.settings.viewer_queue), role=session.role, login=session.name,
                        prompts=session.prompt_bucket(self.settings.prompt_rate_hz, self.settings.prompt_burst))
        pump = asyncio.create_task(viewer.pump())
        self.console.join(viewer)
        log.info("viewer joined", extra={"viewer": viewer.id, "who": session.name, "role": session.role, "remote": request.remote,
                                         "viewers": len(self.console.viewers)})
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
