"""An emulated Hokuyo UTM-30LX speaking SCIP 2.0, on a pseudo-terminal (as the USB model's
``/dev/ttyACM0``) or on loopback TCP (as the -EW model's port 10940), for tests and for running
the base service against the twin: the ``hokuyo`` lidar driver talks to it byte for byte.

It models SCIP2.0 (answered ``0E``, as a sensor already in SCIP 2.0 does), VV/PP/II with the
UTM-30LX's values, BM, QT, RS (also resetting the timer), TM0/1/2 (the adjust mode refuses other
commands with ``0E``), MD/MS (an ``00`` acknowledgement, then a scan each 25 ms with status
``99`` and the remaining-scans count in the echo; scan interval and cluster count applied),
GD/GS (the laser must be on), the parameter errors, the ``;tag`` echo and the 24-bit ms
timestamp that wraps. Ranges come from ``ranges_m()`` (1081 floats, m; NaN = no return, sent as
error code 1). Faults: ``corrupt_next()`` (the next scan's first data line gets a wrong
checksum), ``unplug()``/``replug()`` (power off and on: a new pty, or the TCP connection dropped
and refused meanwhile), ``laser_fault()`` (the scan ends with status 50; MD and BM are refused).

On a pty, ``port`` is a symlink to the current terminal, as udev's ``/dev/serial/by-id`` names
are: a replugged device gets a new terminal but keeps the name the driver was given.
"""

from __future__ import annotations

import argparse
import os
import select
import shutil
import signal
import socket
import tempfile
import threading
import time
import tty
from collections.abc import Callable
from typing import Any

import numpy as np

from services.base.drivers import scip

STEPS = 1081
VERSION = {"VEND": "Hokuyo Automatic Co.,Ltd.", "PROD": "SOKUIKI Sensor TOP-URG UTM-30LX", "FIRM": "1.1.8(emulated)",
           "PROT": "SCIP 2.0", "SERI": "H0000001"}
PARAMETERS = {"MODL": "UTM-30LX", "DMIN": "23", "DMAX": "60000", "ARES": "1440", "AMIN": "0", "AMAX": "1080",
              "AFRT": "540", "SCAN": "2400"}
DMIN_MM, DMAX_MM, AMAX = int(PARAMETERS["DMIN"]), int(PARAMETERS["DMAX"]), int(PARAMETERS["AMAX"])
SCAN_PERIOD_S = 60.0 / int(PARAMETERS["SCAN"])
HARDWARE_TROUBLE = "50"
MAX_BACKLOG_BYTES = 1 << 20  # nobody reads the port: the sensor's output is lost beyond this


def ranges_to_mm(ranges_m: np.ndarray) -> np.ndarray:
    """Metres -> what the UTM-30LX sends (int mm; error code 1 for no return or beyond DMAX,
    4 below DMIN)."""
    r = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
    mm = np.where(np.isfinite(r), np.round(np.nan_to_num(r, nan=0.0) * 1000.0), 0.0)
    out = mm.astype(np.int64)
    out[~np.isfinite(r) | (mm > DMAX_MM)] = 1
    out[np.isfinite(r) & (mm < DMIN_MM)] = 4
    return out


def _cluster(mm: np.ndarray, cluster: int) -> np.ndarray:
    """Adjacent steps merged: the smallest valid range of each group, else its first error code."""
    if cluster <= 1:
        return mm
    pad = -len(mm) % cluster
    groups = np.concatenate([mm, np.full(pad, 0)]).reshape(-1, cluster)
    valid = groups >= scip.ERROR_CODE_LIMIT_MM
    best = np.where(valid, groups, np.iinfo(np.int64).max).min(axis=1)
    return np.where(valid.any(axis=1), best, groups[:, 0])


class ScipEmulator:
    """``listen``: ``"pty"`` or ``"tcp://127.0.0.1:PORT"`` (0: a free port). ``start_ms``: the
    sensor's clock at start (near 2**24 to test the wrap)."""

    def __init__(self, ranges_m: Callable[[], np.ndarray] | None = None, *, listen: str = "pty", start_ms: int = 0,
                 intensities: Callable[[], np.ndarray] | None = None) -> None:
        self.ranges_m = ranges_m or (lambda: np.full(STEPS, 2.0))
        self.intensities = intensities or (lambda: np.full(STEPS, 1500))
        """ME/GE: the intensity of each step (the sensor's unit, up to 2**18 - 1)."""
        self.version = dict(VERSION)
        self.parameters = dict(PARAMETERS)
        self.commands: list[str] = []
        """Every command line received, in order (without its LF)."""
        self.scans_sent, self.laser = 0, False
        self._fault = self._corrupt = self._adjust_mode = False
        self._measurement: dict[str, Any] | None = None
        self._origin_s, self._start_ms = time.monotonic(), start_ms
        self._changed = threading.Condition()
        self._inbox, self._out = bytearray(), bytearray()
        self._requests: list[tuple[Callable[[], None], threading.Event]] = []
        self._wake_r, self._wake_w = os.pipe()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="scip-emulator", daemon=True)
        self._listener: socket.socket | None = None  # TCP: the listening socket, the host's connection
        self._client: socket.socket | None = None
        self._master: int | None = None  # pty: both ends (the slave kept open so that the terminal lives)
        self._slave: int | None = None
        self.device: str | None = None
        """The pty's terminal now (``/dev/pts/N``)."""
        self._dir: str | None = None  # pty: the folder of the port's symlink
        if listen == "pty":
            self._dir = tempfile.mkdtemp(prefix="scip-emulator-")
            self.port = os.path.join(self._dir, "ttyACM0")
        elif listen.startswith("tcp://"):
            host, _, port = listen.removeprefix("tcp://").rpartition(":")
            self._address = (host, int(port))
        else:
            raise ValueError(f"scip emulator: listen must be 'pty' or 'tcp://HOST:PORT', got {listen!r}")
        self._plug()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> ScipEmulator:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        os.write(self._wake_w, b"x")
        if self._thread.is_alive():
            self._thread.join(2.0)
        self._unplug()
        os.close(self._wake_r)
        os.close(self._wake_w)
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> ScipEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def scanning(self) -> bool:
        return self._measurement is not None

    @property
    def host_connected(self) -> bool:
        """A host holds the port: on TCP a client is connected; a plugged pty always is."""
        return self._master is not None or self._client is not None

    def sensor_ms(self, at_s: float | None = None) -> int:
        """The sensor's clock (24-bit ms) now, or at ``time.monotonic()`` value ``at_s``."""
        elapsed_s = (time.monotonic() if at_s is None else at_s) - self._origin_s
        return (self._start_ms + int(elapsed_s * 1000)) % scip.TIMESTAMP_MODULUS

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Block until ``predicate()`` holds (checked after every command and scan); False on timeout."""
        with self._changed:
            return self._changed.wait_for(predicate, timeout_s)

    # ------------------------------------------------------------------ fault injection
    def corrupt_next(self) -> None:
        self._corrupt = True

    def unplug(self) -> None:
        self._in_thread(self._unplug)

    def replug(self) -> None:
        self._in_thread(self._plug)

    def laser_fault(self, active: bool = True) -> None:
        self._fault = active

    def _in_thread(self, action: Callable[[], None]) -> None:
        if not self._thread.is_alive():
            action()
            return
        done = threading.Event()
        self._requests.append((action, done))
        os.write(self._wake_w, b"x")
        if not done.wait(2.0):
            raise TimeoutError("scip emulator: its thread did not act within 2 s")

    def _plug(self) -> None:
        """Power on: a fresh sensor (laser off, timer from 0 unless just constructed)."""
        if self._master is not None or self._listener is not None:
            return
        if self._dir is not None:
            self._master, self._slave = os.openpty()
            tty.setraw(self._slave)
            os.set_blocking(self._master, False)
            self.device = os.ttyname(self._slave)
            os.symlink(self.device, self.port)
        else:
            self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind(self._address)
            self._listener.listen(1)
            self._address = self._listener.getsockname()
            self.port = f"tcp://{self._address[0]}:{self._address[1]}"

    def _unplug(self) -> None:
        """Power off: the port goes away, the state with it."""
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None
        if self._dir is not None and os.path.lexists(self.port):
            os.unlink(self.port)
        for sock in (self._client, self._listener):
            if sock is not None:
                sock.close()
        self._client = self._listener = None
        self._power_cycle()

    def _power_cycle(self) -> None:
        self._measurement, self.laser, self._adjust_mode = None, False, False
        self._inbox.clear()
        self._out.clear()
        self._origin_s, self._start_ms = time.monotonic(), 0

    # ------------------------------------------------------------------ the port
    def _run(self) -> None:
        while not self._stop.is_set():
            while self._requests:
                action, done = self._requests.pop(0)
                action()
                done.set()
            readable = [self._wake_r] + [x for x in (self._master, self._client, self._listener) if x is not None]
            writable = [x for x in (self._master, self._client) if x is not None and self._out]
            due = self._measurement["next_s"] - time.monotonic() if self._measurement else 0.05
            ready, can_write, _ = select.select(readable, writable, [], min(max(due, 0.0), 0.05))
            if self._wake_r in ready:
                os.read(self._wake_r, 512)
            if self._listener is not None and self._listener in ready:
                self._accept()
            for conn in (self._master, self._client):
                if conn is not None and conn in ready:
                    self._receive(conn)
            if self._measurement and time.monotonic() >= self._measurement["next_s"]:
                self._scan_tick()
            self._flush()

    def _accept(self) -> None:
        if self._listener is None:
            return  # unplugged meanwhile
        conn, _ = self._listener.accept()
        if self._client is not None:  # one host at a time: the newest wins
            self._client.close()
            self._power_cycle()
        conn.setblocking(False)
        self._client = conn

    def _receive(self, conn: int | socket.socket) -> None:
        try:
            chunk = os.read(conn, 4096) if isinstance(conn, int) else conn.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            chunk = b""
        if not chunk:
            if conn is self._client:  # the host went away: stop measuring for nobody
                self._client.close()
                self._client = None
                self._measurement, self.laser = None, False
                with self._changed:
                    self._changed.notify_all()
            return
        self._inbox += chunk.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
        while (end := self._inbox.find(b"\n")) >= 0:
            line = self._inbox[:end].decode("ascii", "replace")
            del self._inbox[:end + 1]
            if line:
                self._handle(line)
                with self._changed:
                    self._changed.notify_all()

    def _send(self, data: bytes) -> None:
        if len(self._out) + len(data) <= MAX_BACKLOG_BYTES:
            self._out += data

    def _flush(self) -> None:
        conn = self._master if self._master is not None else self._client
        if conn is None or not self._out:
            return
        try:
            sent = os.write(conn, self._out) if isinstance(conn, int) else conn.send(self._out)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            sent = len(self._out)  # the host is gone: the bytes are lost
        del self._out[:sent]

    # ------------------------------------------------------------------ SCIP 2.0
    def _reply(self, echo: str, status: str, data: bytes = b"") -> None:
        s = status.encode("ascii")
        self._send(echo.encode("ascii") + b"\n" + s + bytes([scip.checksum(s)]) + b"\n" + data + b"\n")

    def _info(self, echo: str, fields: dict[str, str]) -> None:
        lines = b"".join((body := f"{k}:{v}".encode("ascii")) + b";" + bytes([scip.checksum(body)]) + b"\n"
                         for k, v in fields.items())
        self._reply(echo, "00", lines)

    def _handle(self, line: str) -> None:
        self.commands.append(line)
        body, sep, tag = line.partition(";")
        if sep and len(tag) > 16:
            return self._reply(line, "0G")
        if sep and not scip.TAG_PATTERN.fullmatch(tag):
            return self._reply(line, "0H")
        if self._adjust_mode and not body.startswith("TM"):
            return self._reply(line, "0E")
        if body == "VV":
            return self._info(line, self.version)
        if body == "PP":
            return self._info(line, self.parameters)
        if body == "II":
            return self._info(line, self._state())
        if body == "BM":
            status = "01" if self._fault else "02" if self.laser else "00"
            self.laser = self.laser or status == "00"
            return self._reply(line, status)
        if body in ("QT", "RS"):
            self._measurement, self.laser = None, False
            if body == "RS":
                self._origin_s, self._start_ms = time.monotonic(), 0
            return self._reply(line, "00")
        if body.startswith("TM"):
            return self._time_adjust(line, body)
        if body[:2] in scip.CONTINUOUS + scip.SINGLE:
            return self._scan_command(line, body)
        return self._reply(line, "0E")  # SCIP2.0 too: a sensor already in SCIP 2.0 does not know it

    def _state(self) -> dict[str, str]:
        return {"MODL": self.parameters["MODL"], "LASR": "ON" if self.laser else "OFF", "SCSP": "Initial(2400[rpm])",
                "MESM": "Measuring by Normal Mode" if self.scanning else "Idle", "SBPS": "USB only",
                "TIME": scip.encode(self.sensor_ms(), 4).decode("ascii"),
                "STAT": "Laser malfunction" if self._fault else "Sensor works well."}

    def _time_adjust(self, line: str, body: str) -> None:
        control = body[2:]
        if control not in ("0", "1", "2"):
            return self._reply(line, "01")
        if control == "1":
            if not self._adjust_mode:
                return self._reply(line, "04")
            stamp = scip.encode(self.sensor_ms(), 4)
            return self._reply(line, "00", stamp + bytes([scip.checksum(stamp)]) + b"\n")
        on = control == "0"
        if on == self._adjust_mode:
            return self._reply(line, "02" if on else "03")
        self._adjust_mode = on
        if on:  # the adjust mode switches the laser off
            self._measurement, self.laser = None, False
        self._reply(line, "00")

    def _scan_command(self, line: str, body: str) -> None:
        continuous = body[0] == "M"
        if len(body) != (15 if continuous else 12):
            return self._reply(line, "0C")
        fields = [("01", body[2:6]), ("02", body[6:10]), ("03", body[10:12])]
        fields += [("06", body[12:13]), ("07", body[13:15])] if continuous else []
        for code, text in fields:
            if not text.isdigit():
                return self._reply(line, code)
        start, end, cluster = int(body[2:6]), int(body[6:10]), int(body[10:12])
        if end > AMAX:
            return self._reply(line, "04")
        if end < start:
            return self._reply(line, "05")
        if self._fault:
            return self._reply(line, HARDWARE_TROUBLE)
        request = {"body": body, "tag": line[len(body):], "start": start, "end": end, "cluster": cluster}
        if not continuous:
            if not self.laser:
                return self._reply(line, "10")
            return self._reply(line, "00", self._scan_data(request, self.sensor_ms()))
        self._reply(line, "00")
        self.laser = True
        scans = int(body[13:15])
        self._measurement = {**request, "interval": int(body[12]), "remaining": scans if scans else None,
                             "tick": 0, "next_s": time.monotonic() + SCAN_PERIOD_S}

    def _scan_data(self, request: dict[str, Any], stamp_ms: int) -> bytes:
        mm = ranges_to_mm(self.ranges_m())
        if mm.size != STEPS:
            raise ValueError(f"scip emulator: ranges_m() gave {mm.size} ranges, a UTM-30LX has {STEPS}")
        values = _cluster(mm[request["start"]: request["end"] + 1], request["cluster"])
        chars = 2 if request["body"][1] == "S" else 3
        if chars == 2:
            values = np.where(values > 4095, 0, values)  # beyond what 2 characters hold (unverified: sent as 0)
        if request["body"][1] == "E":  # ME/GE: each step's range, then its intensity
            strength = np.asarray(self.intensities(), dtype=np.int64).reshape(-1)[request["start"]: request["end"] + 1]
            pairs = np.empty(2 * len(values), np.int64)
            pairs[0::2], pairs[1::2] = values, _cluster(strength, request["cluster"])
            values = pairs
        block = bytearray(scip.frame_data(scip.encode_array(values, chars)))
        if self._corrupt:
            self._corrupt = False
            end = block.index(b"\n") - 1  # the first data line's checksum character
            block[end] = 0x30 + ((block[end] - 0x30 + 1) & 0x3F)
        stamp = scip.encode(stamp_ms, 4)
        return stamp + bytes([scip.checksum(stamp)]) + b"\n" + bytes(block)

    def _scan_tick(self) -> None:
        m = self._measurement
        if m is None:
            return
        now, due_s = time.monotonic(), m["next_s"]
        m["next_s"] += SCAN_PERIOD_S
        if m["next_s"] < now:  # fell behind: no burst to catch up
            m["next_s"] = now + SCAN_PERIOD_S
        m["tick"] += 1
        body = m["body"]
        if self._fault:  # the laser failed during the scan
            self._reply(body[:13] + "00" + m["tag"], HARDWARE_TROUBLE)
            self._measurement, self.laser = None, False
        elif (m["tick"] - 1) % (m["interval"] + 1) == 0:
            if m["remaining"] is not None:
                m["remaining"] -= 1
            echo = body[:13] + f"{m['remaining'] or 0:02d}" + m["tag"]  # stamped at step 0: a period before it is due
            self._reply(echo, "99", self._scan_data(m, self.sensor_ms(due_s - SCAN_PERIOD_S)))
            self.scans_sent += 1
            if m["remaining"] == 0:
                self._measurement, self.laser = None, False
        with self._changed:
            self._changed.notify_all()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="An emulated Hokuyo UTM-30LX (SCIP 2.0), for a SCIP client to talk to.")
    parser.add_argument("--ranges", metavar="FILE.npy", help="the scan it measures: 1081 ranges (m, NaN = no return); default a 2 m circle")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--tcp", type=int, metavar="PORT", help="serve on tcp://127.0.0.1:PORT (0: a free port)")
    where.add_argument("--pty", action="store_true", help="serve on a pseudo-terminal (the default)")
    args = parser.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):  # either way the pty's symlink is removed
        signal.signal(sig, lambda *_: stop.set())
    listen = f"tcp://127.0.0.1:{args.tcp}" if args.tcp is not None else "pty"
    ranges = np.load(args.ranges).astype(float).ravel() if args.ranges else np.full(STEPS, 2.0)
    if ranges.shape != (STEPS,):
        parser.error(f"--ranges: {args.ranges} holds {ranges.size} ranges, the UTM-30LX measures {STEPS}")
    with ScipEmulator(lambda: ranges, listen=listen) as emulator:
        print(emulator.port, flush=True)
        while not stop.wait(0.5):
            pass


if __name__ == "__main__":
    main()
