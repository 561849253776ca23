"""The real lidar: a Hokuyo UTM-30LX over SCIP 2.0, on USB (``port=/dev/ttyACM0``, a CDC-ACM
serial port through pyserial; the bit rate does not matter) or Ethernet (the -EW model,
``port=tcp://192.168.0.10:10940``, asyncio streams).

At connect: SCIP2.0 (a sensor already in SCIP 2.0 answers ``0E``), QT (a scan left running by a
previous process stops; a sensor left in the TM adjust mode is taken out of it first), VV, PP and
II (the device must be a UTM-30LX; its model, serial number and firmware are kept), a TM0/TM1/TM2
exchange that relates the sensor's clock to the host's, then MD over the whole range of PP
(AMIN..AMAX), continuous. Scans reach ``next_scan`` through a one-slot queue (the newest wins).

Each scan's stamp is its sensor timestamp (24-bit ms, unwrapped) mapped to host time
(``scip.SensorClock``); ranges below 20 mm (error codes) or outside DMIN..DMAX are NaN.
A corrupted line drops that scan only (``stats["checksum_errors"]``). The link is given up, and
reopened every ``reconnect_s`` with the whole handshake again, when it fails (unplugged, I/O
error, end of stream), when no scan came for ``stall_s``, after ``max_bad_scans`` bad scans in
a row, or on an error status (a laser or motor malfunction); meanwhile ``next_scan`` times out,
so the service reports the lidar quiet. ``close()`` sends QT (laser off) and closes the port.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
from typing import Any

import numpy as np

from common.runtime.driver import DriverError
from common.schemas import LidarScan
from services.base.drivers import LidarDriver, scip

log = logging.getLogger("mobigrasp.base.hokuyo")
MAX_RESPONSE_BYTES = 64 * 1024  # a UTM-30LX scan is about 3.4 kB: anything this long without LF LF is noise
TM_EXCHANGES = 3  # TM1 requests; the quickest round trip sets the clock offset


class _Link:
    """An open byte stream to the sensor, cut into SCIP responses (each ending LF LF)."""

    def __init__(self, where: str) -> None:
        self.where = where
        self._buffer = bytearray()

    async def next_response(self, timeout_s: float) -> bytes:
        async with asyncio.timeout(timeout_s):
            while True:
                while self._buffer[:1] == b"\n":  # a stray LF between responses
                    del self._buffer[:1]
                end = self._buffer.find(b"\n\n")
                if end >= 0:
                    block = bytes(self._buffer[: end + 2])
                    del self._buffer[: end + 2]
                    return block
                if len(self._buffer) > MAX_RESPONSE_BYTES:
                    self._buffer.clear()
                    raise scip.ScipFramingError(f"hokuyo lidar: {MAX_RESPONSE_BYTES} bytes from {self.where} without LF LF")
                self._buffer += await self._receive()

    async def open(self) -> None:
        raise NotImplementedError

    async def _receive(self) -> bytes:
        raise NotImplementedError

    async def send(self, data: bytes) -> None:
        raise NotImplementedError

    async def close(self) -> None:
        raise NotImplementedError


class _SerialLink(_Link):
    """pyserial on a thread of its own (reads block), feeding the event loop."""

    def __init__(self, path: str) -> None:
        super().__init__(path)
        self._serial: Any = None
        self._stop = threading.Event()
        self._chunks: asyncio.Queue[bytes | BaseException] = asyncio.Queue()
        self._thread: threading.Thread | None = None

    async def open(self) -> None:
        self._serial = await asyncio.to_thread(self._open_port)
        loop = asyncio.get_running_loop()
        self._thread = threading.Thread(target=self._read_loop, args=(loop,), name="hokuyo-serial", daemon=True)
        self._thread.start()

    def _open_port(self) -> Any:
        import serial

        try:
            port = serial.Serial(self.where, baudrate=115200, timeout=0.05, write_timeout=1.0)
            port.reset_input_buffer()  # what a previous session left unread
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DriverError(f"hokuyo lidar: cannot open {self.where}: {exc}") from exc
        return port

    def _read_loop(self, loop: asyncio.AbstractEventLoop) -> None:
        while not self._stop.is_set():
            try:
                chunk = self._serial.read(max(1, self._serial.in_waiting))
            except Exception as exc:  # noqa: BLE001 - SerialException, OSError, TypeError on a vanished port: all mean gone
                self._post(loop, exc)
                return
            if chunk:
                self._post(loop, chunk)

    def _post(self, loop: asyncio.AbstractEventLoop, item: bytes | BaseException) -> None:
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody waits any more
            loop.call_soon_threadsafe(self._chunks.put_nowait, item)

    async def _receive(self) -> bytes:
        item = await self._chunks.get()
        if isinstance(item, BaseException):
            raise DriverError(f"hokuyo lidar: reading {self.where} failed: {item}") from item
        return item

    async def send(self, data: bytes) -> None:
        try:
            await asyncio.to_thread(self._serial.write, data)
        except Exception as exc:  # noqa: BLE001 - as in _read_loop
            raise DriverError(f"hokuyo lidar: writing to {self.where} failed: {exc}") from exc

    async def close(self) -> None:
        self._stop.set()
        if self._serial is not None:
            with contextlib.suppress(Exception):
                self._serial.cancel_read()
            if self._thread is not None:
                await asyncio.to_thread(self._thread.join, 1.0)
            with contextlib.suppress(Exception):
                self._serial.close()


class _TcpLink(_Link):
    def __init__(self, url: str) -> None:
        super().__init__(url)
        host, _, port = url.removeprefix("tcp://").rpartition(":")
        if not host or not port.isdigit():
            raise DriverError(f"hokuyo lidar: port {url!r} must be tcp://HOST:PORT")
        self._address = (host, int(port))
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def open(self) -> None:
        try:
            async with asyncio.timeout(2.0):
                self._reader, self._writer = await asyncio.open_connection(*self._address)
        except (OSError, TimeoutError) as exc:
            raise DriverError(f"hokuyo lidar: cannot connect to {self.where}: {exc or 'timed out'}") from exc

    def _streams(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        if self._reader is None or self._writer is None:
            raise DriverError(f"hokuyo lidar: {self.where} is not open")
        return self._reader, self._writer

    async def _receive(self) -> bytes:
        reader, _ = self._streams()
        try:
            chunk = await reader.read(65536)
        except OSError as exc:
            raise DriverError(f"hokuyo lidar: reading {self.where} failed: {exc}") from exc
        if not chunk:
            raise DriverError(f"hokuyo lidar: {self.where} closed the connection")
        return chunk

    async def send(self, data: bytes) -> None:
        _, writer = self._streams()
        try:
            writer.write(data)
            await writer.drain()
        except OSError as exc:
            raise DriverError(f"hokuyo lidar: writing to {self.where} failed: {exc}") from exc

    async def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            with contextlib.suppress(OSError):
                await self._writer.wait_closed()


class HokuyoLidar(LidarDriver):
    """``port``: a serial device (``/dev/ttyACM0``) or ``tcp://HOST:PORT``; ``clock``: where host
    time comes from (``now_ns()``; default the system clock); ``reconnect_s``: how often a lost
    sensor is tried again; ``reply_timeout_s``: for each handshake reply; ``stall_s``: no scan for
    this long and the link is given up; ``max_bad_scans``: corrupted scans in a row that do too."""

    def __init__(self, bus: Any = None, *, port: str, clock: Any = None, reconnect_s: float = 1.0,
                 reply_timeout_s: float = 1.0, stall_s: float = 1.0, max_bad_scans: int = 5, intensities: bool = False) -> None:
        super().__init__()
        self.port = port
        self.intensities = intensities
        """Scan with ME (range and intensity per step) instead of MD: ``LidarScan.intensities``."""
        self.reconnect_s, self.reply_timeout_s, self.stall_s, self.max_bad_scans = reconnect_s, reply_timeout_s, stall_s, max_bad_scans
        self._now_ns = clock.now_ns if clock is not None else time.time_ns
        self.version: dict[str, str] = {}
        """VV: VEND, PROD, FIRM, PROT, SERI."""
        self.parameters: dict[str, str] = {}
        """PP: MODL, DMIN, DMAX (mm), ARES, AMIN, AMAX, AFRT (steps), SCAN (rpm)."""
        self.state: dict[str, str] = {}
        """II at the last connect: LASR, SCSP, MESM, SBPS, TIME, STAT."""
        self.stats = {"scans": 0, "checksum_errors": 0, "framing_errors": 0, "status_errors": 0, "link_losses": 0, "reconnects": 0}
        self._sequence = 0
        self._link: _Link | None = None
        self._task: asyncio.Task | None = None
        self._queue: asyncio.Queue[LidarScan] | None = None
        self._unwrapper = scip.TimestampUnwrapper()
        self._clock = scip.SensorClock()
        self._last_stamp_ns = 0
        self._geometry: dict[str, int] = {}  # PP's numbers
        if port.startswith("tcp://"):
            _TcpLink(port)  # a malformed URL is refused now, not at connect

    @property
    def model(self) -> str:
        return self.parameters.get("MODL", "")

    @property
    def serial_number(self) -> str:
        return self.version.get("SERI", "")

    @property
    def firmware(self) -> str:
        return self.version.get("FIRM", "")

    # ------------------------------------------------------------------ lifecycle
    async def connect(self) -> None:
        self._queue = asyncio.Queue(maxsize=1)
        await self._open_session()
        self._task = asyncio.create_task(self._run(), name="hokuyo-lidar")
        await super().connect()

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        link, self._link = self._link, None
        if link is not None:
            with contextlib.suppress(scip.ScipError, OSError):  # best effort: the sensor may be gone
                await link.send(scip.laser_off())
                await self._reply(link, scip.laser_off(), 0.5)
            await link.close()
        await super().close()

    async def next_scan(self, timeout_s: float) -> LidarScan:
        self._require()
        queue = self._scans()
        async with asyncio.timeout(timeout_s):
            return await queue.get()

    def _scans(self) -> asyncio.Queue[LidarScan]:
        """The scan queue, made by ``connect``."""
        if self._queue is None:
            raise DriverError(f"hokuyo lidar on {self.port} is not connected")
        return self._queue

    # ------------------------------------------------------------------ the session
    async def _open_session(self) -> None:
        link: _Link = _TcpLink(self.port) if self.port.startswith("tcp://") else _SerialLink(self.port)
        await link.open()
        try:
            await self._handshake(link)
        except scip.ScipError as exc:
            await link.close()
            raise DriverError(f"hokuyo lidar on {self.port}: {exc}") from exc
        except BaseException:
            await link.close()
            raise
        self._link = link

    async def _request(self, link: _Link, command: bytes, *ok: str) -> scip.Response:
        await link.send(command)
        return (await self._reply(link, command, self.reply_timeout_s)).check(*ok)

    async def _reply(self, link: _Link, command: bytes, timeout_s: float) -> scip.Response:
        """The reply to ``command``; whatever else arrives first (scans of a measurement still
        running, a reply to an earlier session, a partial response) is skipped."""
        echo = command.rstrip(b"\n").decode("ascii")
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                block = await link.next_response(max(0.0, deadline - time.monotonic()))
            except TimeoutError as exc:
                raise DriverError(f"hokuyo lidar: no reply to {echo} from {self.port} within {timeout_s:g} s") from exc
            with contextlib.suppress(scip.ScipError):
                response = scip.split_response(block)
                if response.echo == echo:
                    return response

    async def _handshake(self, link: _Link) -> None:
        await self._request(link, scip.scip2(), "00", "0E")
        if (await self._request(link, scip.laser_off(), "00", "0E")).status == "0E":  # left in the TM adjust mode
            await self._request(link, scip.time_adjust(2))
            await self._request(link, scip.laser_off())
        self.version = scip.parse_info(await self._request(link, scip.version()))
        self.parameters = scip.parse_info(await self._request(link, scip.parameters()))
        self.state = scip.parse_info(await self._request(link, scip.state()))
        if "UTM-30LX" not in self.model and "UTM-30LX" not in self.version.get("PROD", ""):
            raise DriverError(f"hokuyo lidar on {self.port} is a {self.model or self.version.get('PROD', 'unknown device')!r}, "
                              f"not a UTM-30LX")
        try:
            p = {k: int(self.parameters[k]) for k in ("DMIN", "DMAX", "ARES", "AMIN", "AMAX", "AFRT", "SCAN")}
        except (KeyError, ValueError) as exc:
            raise DriverError(f"hokuyo lidar on {self.port}: PP is incomplete or not numeric: {self.parameters}") from exc
        if p["ARES"] <= 0 or p["SCAN"] <= 0 or not 0 <= p["AMIN"] <= p["AMAX"] or not 0 < p["DMIN"] < p["DMAX"]:
            raise DriverError(f"hokuyo lidar on {self.port}: PP's values make no sense: {self.parameters}")
        self._geometry = p
        self._unwrapper, self._clock = scip.TimestampUnwrapper(), scip.SensorClock()  # a new sensor clock each session
        try:
            await self._sync_clock(link)
        except scip.ScipStatusError as exc:  # a firmware without TM: the stamps come from the arrivals alone
            log.warning("hokuyo lidar on %s: no TM time exchange (%s)", self.port, exc)
            await self._request(link, scip.time_adjust(2), "00", "03", "0E")
        await self._request(link, scip.continuous_scan(p["AMIN"], p["AMAX"], intensity=self.intensities))

    async def _sync_clock(self, link: _Link) -> None:
        """TM0, a few TM1 (each between two host times), TM2: the sensor's clock against ours."""
        await self._request(link, scip.time_adjust(0))
        for _ in range(TM_EXCHANGES):
            sent = self._now_ns()
            sensor_ms = scip.parse_time(await self._request(link, scip.time_adjust(1)))
            self._clock.add_sync(self._unwrapper.unwrap(sensor_ms), sent, self._now_ns())
        await self._request(link, scip.time_adjust(2))

    async def _run(self) -> None:
        """Stream scans; when the link fails, drop it and reopen it every ``reconnect_s``."""
        while True:
            link = self._link
            if link is not None:
                try:
                    await self._stream(link)
                except (scip.ScipError, OSError) as exc:
                    self.stats["link_losses"] += 1
                    log.error("hokuyo lidar on %s lost: %s; trying again every %g s", self.port, exc, self.reconnect_s)
                self._link = None
                await asyncio.shield(link.close())  # closed even if close() cancels this task meanwhile
                with contextlib.suppress(asyncio.QueueEmpty):
                    self._scans().get_nowait()  # a scan from before the loss is stale
            await asyncio.sleep(self.reconnect_s)
            try:
                await self._open_session()
            except (scip.ScipError, OSError) as exc:
                log.debug("hokuyo lidar on %s: reconnect failed: %s", self.port, exc)
                continue
            self.stats["reconnects"] += 1
            log.info("hokuyo lidar on %s is back (%s, serial %s)", self.port, self.model, self.serial_number)

    async def _stream(self, link: _Link) -> None:
        bad_in_row = 0
        while True:
            try:
                block = await link.next_response(self.stall_s)
            except TimeoutError as exc:
                raise DriverError(f"hokuyo lidar: no scan from {self.port} for {self.stall_s:g} s") from exc
            arrival_ns = self._now_ns()
            try:
                response = scip.split_response(block)
                if response.command not in ("MD", "ME") or response.status in ("00", "98"):
                    continue  # the MD acknowledgement, the laser back after a fault, a late reply
                scan = scip.parse_scan(response)
            except scip.ScipStatusError:
                self.stats["status_errors"] += 1
                raise
            except scip.ScipError as exc:
                key = "checksum_errors" if isinstance(exc, scip.ScipChecksumError) else "framing_errors"
                self.stats[key] += 1
                bad_in_row += 1
                log.warning("hokuyo lidar on %s: scan dropped: %s", self.port, exc)
                if bad_in_row >= self.max_bad_scans:
                    raise DriverError(f"hokuyo lidar: {bad_in_row} bad scans in a row from {self.port}") from exc
                continue
            bad_in_row = 0
            self._deliver(self._to_message(scan, arrival_ns))

    def _to_message(self, scan: scip.Scan, arrival_ns: int) -> LidarScan:
        p = self._geometry
        stamp = self._clock.stamp_ns(self._unwrapper.unwrap(scan.timestamp_ms), arrival_ns)
        stamp = self._last_stamp_ns = max(stamp, self._last_stamp_ns + 1)
        mm = scan.ranges_mm
        valid = (mm >= max(scip.ERROR_CODE_LIMIT_MM, p["DMIN"])) & (mm <= p["DMAX"])
        ranges = np.where(valid, mm.astype(np.float32) / np.float32(1000.0), np.float32(np.nan)).astype(np.float32)
        step_rad = 2 * math.pi / p["ARES"]
        self._sequence += 1
        return LidarScan(stamp_ns=stamp, sequence=self._sequence, frame_id="lidar",
                         angle_min_rad=(scan.echo.start - p["AFRT"]) * step_rad,
                         angle_increment_rad=step_rad * max(scan.echo.cluster, 1),
                         range_min_m=p["DMIN"] / 1000.0, range_max_m=p["DMAX"] / 1000.0,
                         scan_time_s=60.0 / p["SCAN"], ranges_m=ranges,
                         intensities=None if scan.intensities is None else scan.intensities.astype(np.float32))

    def _deliver(self, message: LidarScan) -> None:
        self.stats["scans"] += 1
        queue = self._scans()
        if queue.full():
            queue.get_nowait()
        queue.put_nowait(message)
