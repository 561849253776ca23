"""The bus: typed publish, subscribe, query and liveliness over one zenoh session, for asyncio.

``Bus`` wraps a zenoh session for one robot. Everything it sends is a :class:`Message` encoded by
the one codec, with the zenoh encoding ``application/x-msgpack;mg.<Name>.v<N>``. Everything it
receives is decoded on the event loop (not on zenoh's threads) when the consumer takes it; a
malformed sample is logged (rate-limited) with its typed error and dropped, and the consumer goes on.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, Generic, Literal, TypeVar

from common.bus.access import AccessDenied, Op
from common.bus.access import check as access_check
from common.bus.channel import Channel, ChannelClosed, RawSample
from common.bus.config import BusConfig
from common.bus.errors import BusConnectError, QueryTimeout, RemoteError
from common.bus.keys import Query, Topic
from common.errors import DecodeError, EncodeError, MobigraspError
from common.logs import RateLimitedLog
from common.schemas import Message
from common.schemas.codec import DEFAULT_OPTIONS, CodecOptions, decode, encode, encoding_of

log = logging.getLogger("mobigrasp.bus")

M = TypeVar("M", bound=Message)
Req = TypeVar("Req", bound=Message)
Resp = TypeVar("Resp", bound=Message)

ERROR_ENCODING = "text/plain;mg.error"
"""Encoding of our error replies, told apart from zenoh's own (a timeout)."""

_PRIORITY_NAMES = {"realtime": "REAL_TIME", "interactive": "INTERACTIVE_HIGH", "data": "DATA", "background": "BACKGROUND"}


def now_ns() -> int:
    """The robot clock used for ``stamp_ns`` fields: wall-clock nanoseconds."""
    return time.time_ns()


def qos(topic: Topic) -> dict[str, Any]:
    """The zenoh publisher options a topic declares (congestion control, priority, express)."""
    import zenoh

    return {
        "congestion_control": zenoh.CongestionControl.BLOCK if topic.reliable_block else zenoh.CongestionControl.DROP,
        "priority": getattr(zenoh.Priority, _PRIORITY_NAMES[topic.priority]),
        "express": topic.express,
    }


class Publisher(Generic[M]):
    """A declared zenoh publisher for one topic key; ``put`` encodes and sends one message."""

    def __init__(self, bus: "Bus", topic: Topic[M], key: str, options: CodecOptions) -> None:
        import zenoh

        self.topic = topic
        self.key = key
        self._bus = bus
        self._options = options
        self._encoding = zenoh.Encoding(encoding_of(topic.message))
        bus.check_access("put", key)
        self._publisher = bus.session.declare_publisher(key, encoding=self._encoding, **qos(topic))
        self.sent = 0

    def put(self, message: M) -> None:
        """Encode and send. Raises :class:`EncodeError` for a message of the wrong type."""
        if type(message) is not self.topic.message:
            raise EncodeError(
                f"{type(message).__name__} sent on a key declared for {self.topic.message.__name__}",
                key=self.key,
                schema=self.topic.message.schema_id(),
            )
        self.put_bytes(encode(message, self._options, key=self.key))

    def put_bytes(self, payload: Any) -> None:
        """Send bytes already encoded for this topic: ``bytes``, or a received ``RawSample.zbytes``
        (a relay forwards zenoh's buffer without copying it)."""
        self._publisher.put(payload)
        self.sent += 1
        self._bus._count(self.key)

    def close(self) -> None:
        self._publisher.undeclare()


class _Subscriber:
    """Common machinery: a zenoh subscriber whose callback fills a channel."""

    def __init__(self, bus: "Bus", keyexpr: str, policy: Literal["latest", "fifo"], depth: int, liveliness: bool = False) -> None:
        import zenoh

        bus.check_access("watch" if liveliness else "subscribe", keyexpr)
        self.keyexpr = keyexpr
        self._channel: Channel[RawSample] = Channel(bus.loop, policy, depth)
        push = self._channel.push_threadsafe
        delete = zenoh.SampleKind.DELETE

        def on_sample(sample: Any) -> None:  # zenoh thread: hand over and return; read on the loop
            # nothing more is read here: even a payload's length lets go of the GIL and takes it
            # back, up to 5 ms a sample beside a busy loop, and the link behind it backs up
            push(RawSample(sample, sample.kind == delete))

        handler = zenoh.handlers.Callback(on_sample, indirect=False)
        if liveliness:
            self._sub = bus.session.liveliness().declare_subscriber(keyexpr, handler, history=True)
        else:
            self._sub = bus.session.declare_subscriber(keyexpr, handler)
        bus._closers.append(self.close)

    @property
    def received(self) -> int:
        return self._channel.received

    @property
    def dropped(self) -> int:
        return self._channel.dropped

    async def next_raw(self, timeout_s: float | None = None) -> RawSample:
        """The next raw sample; ``TimeoutError`` after ``timeout_s``; ``StopAsyncIteration`` once closed."""
        try:
            return await self._channel.get(timeout_s)
        except ChannelClosed:
            raise StopAsyncIteration from None

    def close(self) -> None:
        if not self._channel.closed:
            self._channel.close()
            try:
                self._sub.undeclare()
            except Exception:  # session already closed: the subscriber is gone with it
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RawSubscription(_Subscriber):
    """Undecoded samples on any key expression (tools: ``echo``, ``hz``, liveliness watches)."""

    def __aiter__(self) -> AsyncIterator[RawSample]:
        return self

    async def __anext__(self) -> RawSample:
        return await self.next_raw()


class Subscription(_Subscriber, Generic[M]):
    """Typed messages of one topic, as an async iterator. Malformed samples are dropped (and logged,
    rate-limited); ``malformed`` counts them."""

    def __init__(self, bus: "Bus", topic: Topic[M], keyexpr: str, policy: Literal["latest", "fifo"], depth: int) -> None:
        super().__init__(bus, keyexpr, policy, depth)
        self.topic = topic
        self.malformed = 0
        self._last: RawSample | None = None
        self._warn = bus._malformed_log

    def __aiter__(self) -> AsyncIterator[M]:
        return self

    async def __anext__(self) -> M:
        return await self.recv()

    async def recv(self, timeout_s: float | None = None) -> M:
        """The next well-formed message. ``TimeoutError`` if none within ``timeout_s``."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            raw = await self.next_raw(None if deadline is None else max(0.0, deadline - time.monotonic()))
            try:
                message = decode(raw.payload, self.topic.message)
            except DecodeError as exc:  # the key is read only here: each read crosses into zenoh
                self.malformed += 1
                key = raw.key
                err = exc.with_context(key=key)
                self._warn.warning(key, f"dropped malformed sample: {err}", key=key, schema=err.schema, field=err.field)
                continue
            self._last = raw
            return message

    @property
    def last_key(self) -> str | None:
        """The key of the last message returned (useful with wildcard subscriptions)."""
        return self._last.key if self._last is not None else None


MAX_PENDING_QUERIES = 32
"""Queries one queryable holds at a time (handed to the loop or being answered). A query beyond it
is answered at once, on zenoh's thread, with an error reply saying the server is overloaded: the
querier learns why (a ``RemoteError``) instead of waiting for its timeout, and a flood of queries
holds at most this many payloads and tasks."""


class Queryable:
    """Serves one query key: decodes each request, awaits the handler, replies with its response.
    A handler error is sent back as a zenoh error reply naming it; the queryable keeps serving.
    At most ``max_pending`` queries are in hand at once; ``overloaded`` counts those refused."""

    def __init__(self, bus: "Bus", spec: Query[Req, Resp], key: str, handler: Callable[[Req, str], Awaitable[Resp]],
                 max_pending: int = MAX_PENDING_QUERIES) -> None:
        import zenoh

        bus.check_access("serve", key)
        self.key = key
        self._bus = bus
        self._spec = spec
        self._handler = handler
        self._encoding = zenoh.Encoding(encoding_of(spec.response))
        self._error_encoding = zenoh.Encoding(ERROR_ENCODING)
        self._tasks: set[asyncio.Task[None]] = set()
        self._lock = threading.Lock()
        self.max_pending = max_pending
        self.pending = 0
        self.overloaded = 0
        loop = bus.loop

        def on_query(query: Any) -> None:  # zenoh thread: admit within the bound, or refuse at once
            with self._lock:
                admitted = self.pending < self.max_pending
                if admitted:
                    self.pending += 1
                else:
                    self.overloaded += 1
            if not admitted:
                bus._malformed_log.warning(f"overloaded {key}", f"query refused: {self.max_pending} pending", key=key)
                try:
                    query.reply_err(f"overloaded: {self.max_pending} queries pending on {key}", encoding=self._error_encoding)
                finally:
                    query.drop()
                return
            try:
                loop.call_soon_threadsafe(self._start, query)
            except RuntimeError:  # loop closed during shutdown
                self._finished()
                query.drop()

        self._queryable = bus.session.declare_queryable(key, zenoh.handlers.Callback(on_query, indirect=False))
        bus._closers.append(self.close)

    def _finished(self) -> None:
        with self._lock:
            self.pending -= 1

    def _start(self, query: Any) -> None:
        task = self._bus.loop.create_task(self._answer(query))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _answer(self, query: Any) -> None:
        key = str(query.key_expr)
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                request = decode(payload, self._spec.request, key=key)
            except DecodeError as exc:
                self._bus._malformed_log.warning(key, f"rejected malformed request: {exc}", key=key, field=exc.field)
                query.reply_err(f"DecodeError: {exc}", encoding=self._error_encoding)
                return
            try:
                response = await self._handler(request, key)
                if type(response) is not self._spec.response:
                    raise EncodeError(f"handler returned {type(response).__name__}, expected {self._spec.response.__name__}", key=key)
                query.reply(key, encode(response, key=key), encoding=self._encoding)
            except MobigraspError as exc:
                query.reply_err(f"{type(exc).__name__}: {exc}", encoding=self._error_encoding)
            except Exception as exc:  # a bug in the handler must not take the service down
                log.exception("query handler failed", extra={"key": key})
                query.reply_err(f"internal error: {type(exc).__name__}: {exc}", encoding=self._error_encoding)
        finally:
            query.drop()
            self._finished()

    def close(self) -> None:
        try:
            self._queryable.undeclare()
        except Exception:
            pass
        for task in list(self._tasks):
            task.cancel()


class Bus:
    """One zenoh session of one process, for one robot. Open it with ``await Bus.open(config)`` or
    ``async with await Bus.open(config) as bus``."""

    def __init__(self, session: Any, config: BusConfig, loop: asyncio.AbstractEventLoop) -> None:
        self.session = session
        self.config = config
        self.robot = config.robot
        self.loop = loop
        self._publishers: dict[str, Publisher[Any]] = {}
        self._closers: list[Callable[[], None]] = []
        self._counts: dict[str, int] = {}
        self._malformed_log = RateLimitedLog(log)
        self._tokens: list[Any] = []

    @classmethod
    async def open(cls, config: BusConfig | None = None, *, retry_until_s: float = 0.0) -> "Bus":
        """Open a session; keep retrying for ``retry_until_s`` seconds if the router is not up yet.
        Raises :class:`BusConnectError` naming the endpoints when it gives up."""
        import zenoh

        config = config or BusConfig.from_env()
        deadline = time.monotonic() + retry_until_s
        delay = 0.2
        while True:
            try:
                session = await asyncio.to_thread(zenoh.open, config.to_zenoh())
                return cls(session, config, asyncio.get_running_loop())
            except zenoh.ZError as exc:
                if time.monotonic() + delay > deadline:
                    who = ""
                    if config.secure:  # a refused certificate looks like an absent router from here
                        who = (f" as identity {config.identity!r} with {config.security_dir}'s certificate: the router is not "
                               "there, or it refused the certificate (another CA, expired, revoked; its log names the reason)")
                    else:
                        from common.security import default_dir

                        if (default_dir(config.robot) / "security.json").exists():
                            who = (f" (this machine has certificates in {default_dir(config.robot)}: if the bus is secure, "
                                   f"export MOBIGRASP_SECURITY_DIR={default_dir(config.robot)})")
                    log.error("cannot join the bus", extra={"endpoints": ",".join(config.connect), "identity": config.identity})
                    raise BusConnectError(f"cannot reach the bus at {', '.join(config.connect)}{who}: {exc}") from exc
                log.info("bus not reachable yet, retrying", extra={"endpoints": ",".join(config.connect), "retry_s": delay})
                await asyncio.sleep(delay)
                delay = min(delay * 2, 2.0)

    async def close(self) -> None:
        for closer in reversed(self._closers):
            closer()
        self._closers.clear()
        for token in self._tokens:
            try:
                token.undeclare()
            except Exception:
                pass
        await asyncio.to_thread(self.session.close)

    async def __aenter__(self) -> "Bus":
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ------------------------------------------------------------------ access
    @property
    def identity(self) -> str | None:
        """Who this process is on the bus (``MOBIGRASP_IDENTITY``); None: not checked here."""
        return self.config.identity

    def check_access(self, op: Op, keyexpr: str) -> None:
        """Raise :class:`AccessDenied` (and log it) when the access table does not give this
        process's identity ``op`` on ``keyexpr``: refused here, before the router would drop it."""
        try:
            access_check(self.config.identity, op, keyexpr, self.robot)
        except AccessDenied as exc:
            log.error("access denied", extra={"identity": exc.identity, "op": op, "key": keyexpr})
            raise

    # ------------------------------------------------------------------ publish / subscribe
    def publisher(self, topic: Topic[M], *, options: CodecOptions = DEFAULT_OPTIONS, **parts: str) -> Publisher[M]:
        """The publisher for ``topic`` (declared once per key and reused)."""
        key = topic.key(self.robot, **parts)
        pub = self._publishers.get(key)
        if pub is None:
            pub = Publisher(self, topic, key, options)
            self._publishers[key] = pub
            self._closers.append(pub.close)
        return pub

    async def publish(self, topic: Topic[M], message: M, **parts: str) -> None:
        """Encode and send ``message`` on ``topic`` (zenoh's put does not block on a DROP key)."""
        self.publisher(topic, options=DEFAULT_OPTIONS, **parts).put(message)

    def subscribe(
        self,
        topic: Topic[M],
        *,
        policy: Literal["latest", "fifo"] | None = None,
        depth: int | None = None,
        **parts: str,
    ) -> Subscription[M]:
        """Subscribe to ``topic``; missing key parts match any value. ``policy`` and ``depth``
        default to the topic's declaration."""
        keyexpr = topic.wildcard(self.robot, **parts)
        return Subscription(self, topic, keyexpr, policy or topic.policy, depth or topic.depth)

    def subscribe_raw(self, keyexpr: str, *, policy: Literal["latest", "fifo"] = "fifo", depth: int = 1024) -> RawSubscription:
        """Undecoded samples on any key expression."""
        return RawSubscription(self, keyexpr, policy, depth)

    # ------------------------------------------------------------------ query
    def serve(self, spec: Query[Req, Resp], handler: Callable[[Req], Awaitable[Resp]], **parts: str) -> Queryable:
        """Answer queries on ``spec`` with ``handler`` (an async function request -> response)."""
        return Queryable(self, spec, spec.key(self.robot, **parts), lambda request, _key: handler(request))

    def serve_wildcard(self, spec: Query[Req, Resp], handler: Callable[[Req, str], Awaitable[Resp]], **parts: str) -> Queryable:
        """Answer queries on every key of ``spec`` (missing parts match anything); the handler
        also gets the concrete key (the action server reads the goal id from it)."""
        return Queryable(self, spec, spec.wildcard(self.robot, **parts), handler)

    async def query(self, spec: Query[Req, Resp], request: Req, *, timeout_s: float | None = None, **parts: str) -> Resp:
        """Send ``request`` and return the first reply. Raises :class:`QueryTimeout` when nothing
        answers within ``timeout_s`` (default: the key's), :class:`RemoteError` when the server
        replied with an error, :class:`DecodeError` when the reply is malformed."""
        key = spec.key(self.robot, **parts)
        payload = encode(request, key=key)
        raw = await self._get(key, payload, encoding_of(spec.request), spec.timeout_s if timeout_s is None else timeout_s)
        return decode(raw, spec.response, key=key)

    async def _get(self, key: str, payload: bytes, encoding: str, timeout_s: float) -> bytes:
        import zenoh

        self.check_access("ask", key)
        loop = self.loop
        answer: asyncio.Future[tuple[bool, bytes]] = loop.create_future()

        def settle(value: tuple[bool, bytes] | None) -> None:
            if answer.done():
                return
            if value is None:
                answer.set_exception(QueryTimeout(key, timeout_s))
            else:
                answer.set_result(value)

        settled = threading.Event()  # only the first answer counts: later replies schedule nothing

        def on_reply(reply: Any) -> None:  # zenoh thread
            if settled.is_set():
                return
            ok = reply.ok
            if ok is not None:
                value: tuple[bool, bytes] | None = (True, ok.payload.to_bytes())
            elif str(reply.err.encoding) == ERROR_ENCODING:
                value = (False, reply.err.payload.to_bytes())
            else:  # zenoh's own error reply: the query timed out before an answer came
                value = None
            settled.set()
            try:
                loop.call_soon_threadsafe(settle, value)
            except RuntimeError:
                pass

        def on_done() -> None:  # zenoh thread: all replies in, or timed out
            if settled.is_set():
                return
            try:
                loop.call_soon_threadsafe(settle, None)
            except RuntimeError:
                pass

        self.session.get(
            key,
            zenoh.handlers.Callback(on_reply, on_done, indirect=False),
            payload=payload,
            encoding=zenoh.Encoding(encoding),
            timeout=timeout_s,
        )
        try:
            ok, data = await asyncio.wait_for(answer, timeout_s + 1.0)
        except asyncio.TimeoutError:
            raise QueryTimeout(key, timeout_s) from None
        if not ok:
            raise RemoteError(key, data.decode("utf-8", "replace"))
        return data

    # ------------------------------------------------------------------ liveliness
    def declare_token(self, key: str) -> Any:
        """Declare a liveliness token; it vanishes when this session closes or the process dies."""
        self.check_access("token", key)
        token = self.session.liveliness().declare_token(key)
        self._tokens.append(token)
        return token

    def watch_liveliness(self, keyexpr: str) -> RawSubscription:
        """Liveliness changes on ``keyexpr``: a PUT sample when a token appears (present ones are
        reported at once), a DELETE (``deleted`` True) when it goes away."""
        return RawSubscription(self, keyexpr, "fifo", 1024, liveliness=True)

    async def alive(self, keyexpr: str, timeout_s: float = 1.0) -> list[str]:
        """Keys of the liveliness tokens present now under ``keyexpr``."""
        import zenoh

        loop = self.loop
        self.check_access("watch", keyexpr)
        found: list[str] = []
        done: asyncio.Future[None] = loop.create_future()

        def on_reply(reply: Any) -> None:  # zenoh thread: collect here, one hand-off when done
            if reply.ok is not None:
                found.append(str(reply.ok.key_expr))

        def finish() -> None:  # loop thread
            if not done.done():
                done.set_result(None)

        def on_done() -> None:
            try:
                loop.call_soon_threadsafe(finish)
            except RuntimeError:
                pass

        self.session.liveliness().get(keyexpr, zenoh.handlers.Callback(on_reply, on_done, indirect=False), timeout=timeout_s)
        try:
            await asyncio.wait_for(done, timeout_s + 1.0)
        except asyncio.TimeoutError:
            raise QueryTimeout(keyexpr, timeout_s) from None
        return sorted(set(found))

    # ------------------------------------------------------------------ rates
    def _count(self, key: str) -> None:
        self._counts[key] = self._counts.get(key, 0) + 1

    def publish_counts(self) -> dict[str, int]:
        """Messages published so far, by key (the heartbeat turns these into rates)."""
        return dict(self._counts)
