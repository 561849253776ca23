"""The Hokuyo SCIP 2.0 protocol (URG/UTM laser range finders) as pure functions, no I/O: the
framing, the 6-bit character encoding, the command builders, the response parsers, the status
table, and the mapping of the sensor's 24-bit millisecond clock to host time.

Framing (SCIP 2.0, Hokuyo C-42-03320B section 7): a command is ASCII ending in LF. A response is
the command echo, a status line (2 characters + checksum character), data lines each ending with
its checksum character, then an empty line (so LF LF ends it). The checksum of a line is the sum
of its data bytes, lower 6 bits, plus 0x30. In VV/PP/II lines (``KEY:VALUE;S``) the ``;`` is not
summed. Scan data are one block cut into lines of 64 characters (the last may be shorter), each
with its own checksum; the values span line breaks, so the lines are joined after checking.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from common.errors import MobigraspError

LINE_DATA_BYTES = 64  # characters of scan data per line, before the checksum character
TIMESTAMP_MODULUS = 1 << 24  # the sensor's ms counter wraps here (about 4.66 h)
ERROR_CODE_LIMIT_MM = 20  # UTM-30LX: a "range" below this is an error code, not a distance
TAG_PATTERN = re.compile(r"[A-Za-z0-9 ._+@]{0,16}")  # the string characters a command may carry

# UTM-30LX range error codes (C-42-03320B table 4)
UTM_RANGE_ERRORS = {1: "no object in the range", 2: "object is too near (internal error)",
                    3: "measurement error (may be due to interference)", 4: "object out of range (at the near end)",
                    5: "other errors"}

# Status codes (C-42-03320B sections 8 and 9): every command may answer these ...
COMMON_STATUS = {
    "00": "command received without error", "99": "scan data follow",
    "0A": "unable to create transmission data or reply command internally",
    "0B": "buffer shortage or command repeated that is already processed",
    "0C": "command with insufficient parameters 1", "0D": "undefined command 1", "0E": "undefined command 2",
    "0F": "command with insufficient parameters 2", "0G": "string characters in the command exceed 16 letters",
    "0H": "string characters have invalid letters", "0I": "sensor is in firmware update mode",
}
_SCAN_PARAMETERS = {"01": "starting step has a non-numeric value", "02": "end step has a non-numeric value",
                    "03": "cluster count has a non-numeric value", "04": "end step is out of range",
                    "05": "end step is smaller than starting step"}
# ... and these are each command's own
COMMAND_STATUS = {
    "MD": {**_SCAN_PARAMETERS, "06": "scan interval has a non-numeric value", "07": "number of scans has a non-numeric value",
           "98": "resumption of process after confirming normal laser operation"},
    "GD": {**_SCAN_PARAMETERS, "10": "laser is off"},
    "BM": {"01": "unable to control due to laser malfunction", "02": "laser is already on"},
    "TM": {"01": "invalid control code", "02": "adjust mode on requested while it is already on",
           "03": "adjust mode off requested while it is already off", "04": "adjust mode is off when the time was requested"},
    "SCIP2.0": {"0E": "already in SCIP 2.0 (the command is unknown there)"},
}
COMMAND_STATUS["MS"] = COMMAND_STATUS["ME"] = COMMAND_STATUS["MD"]
COMMAND_STATUS["GS"] = COMMAND_STATUS["GE"] = COMMAND_STATUS["GD"]
CONTINUOUS, SINGLE = ("MD", "MS", "ME"), ("GD", "GS", "GE")


class ScipError(MobigraspError, ValueError):
    """Bytes from the sensor that are not valid SCIP 2.0, or a command that cannot be built."""


class ScipChecksumError(ScipError):
    """A line's checksum character does not match its bytes (a corrupted line)."""


class ScipFramingError(ScipError):
    """A response is cut short, has the wrong shape, or answers another command."""


class ScipStatusError(ScipError):
    """The sensor refused the command or reports a fault; ``code`` is the 2-character status."""

    def __init__(self, command: str, code: str) -> None:
        self.command, self.code = command, code
        self.meaning = status_meaning(command, code) or "unknown status code"
        super().__init__(f"SCIP {command}: status {code!r} ({self.meaning})")


# ------------------------------------------------------------------------------- characters
def checksum(data: bytes) -> int:
    """The checksum character (as a byte value) of a line's data bytes."""
    return (sum(data) & 0x3F) + 0x30


def encode(value: int, chars: int) -> bytes:
    """``value`` in ``chars`` (2, 3 or 4) characters of 6 bits + 0x30, most significant first."""
    if chars not in (2, 3, 4) or not 0 <= value < 1 << (6 * chars):
        raise ScipError(f"SCIP: {value} does not fit in {chars} characters (0..{(1 << (6 * chars)) - 1})")
    return bytes(((value >> (6 * (chars - 1 - k))) & 0x3F) + 0x30 for k in range(chars))


def decode(text: bytes, chars: int | None = None) -> int:
    """The value of 2 to 4 encoded characters."""
    if len(text) != (chars or len(text)) or not 2 <= len(text) <= 4:
        raise ScipFramingError(f"SCIP: expected {chars or '2 to 4'} encoded characters, got {len(text)} ({text!r})")
    return int(decode_array(text, len(text))[0])


def encode_array(values: np.ndarray, chars: int) -> bytes:
    """Each value in ``chars`` characters, concatenated (scan data: 3 for MD/GD, 2 for MS/GS)."""
    v = np.asarray(values, dtype=np.int64)
    if v.size and (v.min() < 0 or v.max() >= 1 << (6 * chars)):
        raise ScipError(f"SCIP: values {v.min()}..{v.max()} do not fit in {chars} characters")
    out = np.empty((v.size, chars), dtype=np.uint8)
    for k in range(chars):
        out[:, k] = ((v >> (6 * (chars - 1 - k))) & 0x3F) + 0x30
    return out.tobytes()


def decode_array(text: bytes, chars: int) -> np.ndarray:
    """Concatenated ``chars``-character values -> uint32 array."""
    raw = np.frombuffer(text, dtype=np.uint8)
    if chars < 1 or raw.size % chars:
        raise ScipFramingError(f"SCIP: {raw.size} data characters are not a whole number of {chars}-character values")
    bad = np.flatnonzero((raw < 0x30) | (raw > 0x6F))
    if bad.size:
        raise ScipFramingError(f"SCIP: data character {bytes(raw[bad[:1]])!r} at {bad[0]} is outside the encoding (0x30..0x6F)")
    six = (raw - 0x30).astype(np.uint32).reshape(-1, chars)
    value: np.ndarray = np.zeros(six.shape[0], dtype=np.uint32)
    for k in range(chars):
        value = (value << 6) | six[:, k]
    return value


def frame_data(payload: bytes) -> bytes:
    """A data block as it goes on the wire: lines of 64 characters + checksum + LF."""
    return b"".join(chunk + bytes([checksum(chunk)]) + b"\n"
                    for chunk in (payload[i:i + LINE_DATA_BYTES] for i in range(0, len(payload), LINE_DATA_BYTES)))


def join_data_lines(lines: tuple[bytes, ...] | list[bytes], command: str, first_line: int) -> bytes:
    """Check each line of a data block (checksum, 64 characters except the last) and join them.
    ``first_line`` is the 1-based line number of ``lines[0]`` in the response, for the messages."""
    if not lines:
        raise ScipFramingError(f"SCIP {command}: the data block is missing (truncated response)")
    full = lines[:-1]
    for i, line in enumerate(full):
        if len(line) != LINE_DATA_BYTES + 1:
            raise ScipFramingError(f"SCIP {command}: line {first_line + i} has {len(line) - 1} data characters; "
                                   f"every line of a data block but the last has {LINE_DATA_BYTES} (truncated block)")
    if len(lines[-1]) > LINE_DATA_BYTES + 1:
        raise ScipFramingError(f"SCIP {command}: line {first_line + len(full)} has {len(lines[-1]) - 1} data characters "
                               f"(a data line has at most {LINE_DATA_BYTES})")
    body = b""
    if full:  # all full lines at once: 65 bytes each, the checksum last
        grid = np.frombuffer(b"".join(full), dtype=np.uint8).reshape(-1, LINE_DATA_BYTES + 1)
        expected = (grid[:, :LINE_DATA_BYTES].sum(axis=1, dtype=np.uint32) & 0x3F) + 0x30
        bad = np.flatnonzero(expected != grid[:, LINE_DATA_BYTES])
        if bad.size:
            k = int(bad[0])
            _raise_checksum(command, first_line + k, int(expected[k]), int(grid[k, LINE_DATA_BYTES]))
        body = grid[:, :LINE_DATA_BYTES].tobytes()
    return body + checked_line(lines[-1], command, first_line + len(full))


def checked_line(line: bytes, command: str, number: int) -> bytes:
    """A line's data, its checksum character (the last byte) checked; ``number`` is its 1-based
    line number in the response, for the message."""
    if len(line) < 2:
        raise ScipFramingError(f"SCIP {command}: line {number} {line!r} has no data before its checksum")
    if checksum(line[:-1]) != line[-1]:
        _raise_checksum(command, number, checksum(line[:-1]), line[-1])
    return line[:-1]


def _raise_checksum(command: str, line: int, expected: int, got: int) -> None:
    raise ScipChecksumError(f"SCIP {command}: line {line} checksum {chr(got)!r}, expected {chr(expected)!r} (corrupted line)")


# ------------------------------------------------------------------------------- commands
def command(text: str, tag: str | None = None) -> bytes:
    """A command line: ``text`` (symbol and parameters), the optional ``;tag`` the sensor echoes
    back (up to 16 letters, digits, space and ``._+@``), and LF."""
    if tag is not None and not TAG_PATTERN.fullmatch(tag):
        raise ScipError(f"SCIP {text[:2]}: tag {tag!r} must be up to 16 letters, digits, space or '._+@'")
    return (text + (f";{tag}" if tag is not None else "") + "\n").encode("ascii")


def scip2(tag: str | None = None) -> bytes:
    return command("SCIP2.0", tag)


def version(tag: str | None = None) -> bytes:
    """VV: vendor, product, firmware, protocol, serial number."""
    return command("VV", tag)


def parameters(tag: str | None = None) -> bytes:
    """PP: model, range limits (mm), angular resolution and range (steps), motor speed (rpm)."""
    return command("PP", tag)


def state(tag: str | None = None) -> bytes:
    """II: laser, motor, measuring mode, bit rate, time, sensor status."""
    return command("II", tag)


def laser_on(tag: str | None = None) -> bytes:
    return command("BM", tag)


def laser_off(tag: str | None = None) -> bytes:
    """QT: the laser off, any continuous scan stopped."""
    return command("QT", tag)


def reset(tag: str | None = None) -> bytes:
    """RS: settings back to their defaults, laser off, scanning stopped, the timer reset."""
    return command("RS", tag)


def time_adjust(control: int, tag: str | None = None) -> bytes:
    """TM0 (adjust mode on), TM1 (request the time), TM2 (adjust mode off)."""
    if control not in (0, 1, 2):
        raise ScipError(f"SCIP TM: control code must be 0, 1 or 2, got {control}")
    return command(f"TM{control}", tag)


def _steps(symbol: str, start: int, end: int, cluster: int) -> str:
    if not 0 <= start <= end <= 9999 or not 0 <= cluster <= 99:
        raise ScipError(f"SCIP {symbol}: steps {start}..{end} (0 <= start <= end <= 9999) or cluster count {cluster} (0..99) invalid")
    return f"{symbol}{start:04d}{end:04d}{cluster:02d}"


def continuous_scan(start: int, end: int, cluster: int = 1, interval: int = 0, scans: int = 0,
                    tag: str | None = None, chars: int = 3, intensity: bool = False) -> bytes:
    """MD (3-character ranges, up to 262 m), MS (2 characters, up to 4095 mm) or, with
    ``intensity``, ME (3-character range and intensity pairs): ``scans`` scans (0: until QT) of
    steps ``start..end``, ``cluster`` adjacent steps merged (their minimum), skipping
    ``interval`` scans between two sent."""
    symbol = "ME" if intensity and chars == 3 else {3: "MD", 2: "MS"}.get(chars) if not intensity else None
    if symbol is None or not 0 <= interval <= 9 or not 0 <= scans <= 99:
        raise ScipError(f"SCIP MD/MS: chars {chars} (2 or 3), scan interval {interval} (0..9) or number of scans {scans} (0..99) invalid")
    return command(f"{_steps(symbol, start, end, cluster)}{interval}{scans:02d}", tag)


def single_scan(start: int, end: int, cluster: int = 1, tag: str | None = None, chars: int = 3, intensity: bool = False) -> bytes:
    """GD (3-character ranges), GS (2 characters) or, with ``intensity``, GE (3-character range
    and intensity pairs): the latest scan of steps ``start..end``; the laser must be on (BM)."""
    symbol = "GE" if intensity and chars == 3 else {3: "GD", 2: "GS"}.get(chars) if not intensity else None
    if symbol is None:
        raise ScipError(f"SCIP GD/GS/GE: chars must be 2 or 3 (3 with intensity), got {chars}")
    return command(_steps(symbol, start, end, cluster), tag)


# ------------------------------------------------------------------------------- responses
def command_name(echo: str) -> str:
    """The command an echo belongs to, as the status table knows it (``MD``, ``TM``, ``SCIP2.0``)."""
    return "SCIP2.0" if echo.startswith("SCIP2.0") else echo[:2]


def status_meaning(command: str, code: str) -> str | None:
    """What status ``code`` means in reply to ``command`` (None: not in the specification)."""
    name = command_name(command)
    own = COMMAND_STATUS.get(name, {})
    if code in own:
        return own[code]
    if code.isdigit() and name in CONTINUOUS and 21 <= int(code) <= 49:
        return "processing stopped to verify the error"
    if code.isdigit() and name in CONTINUOUS + SINGLE and 50 <= int(code) <= 98:
        return "hardware trouble (laser, motor malfunction)"
    return COMMON_STATUS.get(code)


@dataclass(frozen=True)
class Response:
    """One reply: ``echo`` (the command line as sent, with its ``;tag``), ``status`` (2
    characters, its checksum checked) and the data lines (each still ending with its checksum)."""

    echo: str
    status: str
    lines: tuple[bytes, ...]

    @property
    def command(self) -> str:
        return command_name(self.echo)

    def check(self, *ok: str) -> "Response":
        """Itself if the status is one of ``ok`` (default ``00``), else ``ScipStatusError``."""
        if self.status not in (ok or ("00",)):
            raise ScipStatusError(self.echo, self.status)
        return self


def split_response(block: bytes, expected_echo: str | None = None) -> Response:
    """Parse one response (everything up to and including LF LF)."""
    if not block.endswith(b"\n\n"):
        raise ScipFramingError(f"SCIP: response {block[:20]!r}... does not end with LF LF (truncated)")
    lines = block[:-2].split(b"\n")
    echo = lines[0].decode("ascii", "replace")
    if expected_echo is not None and echo != expected_echo:
        raise ScipFramingError(f"SCIP: expected the echo {expected_echo!r}, got {echo!r} (a reply to another command)")
    if len(lines) < 2 or any(not line for line in lines):
        raise ScipFramingError(f"SCIP {command_name(echo)}: response has no status line or an empty line inside: {block[:40]!r}")
    status = lines[1]
    if len(status) != 3:
        raise ScipFramingError(f"SCIP {command_name(echo)}: status line {status!r} must be 2 characters and a checksum")
    if checksum(status[:2]) != status[2]:
        _raise_checksum(command_name(echo), 2, checksum(status[:2]), status[2])
    return Response(echo, status[:2].decode("ascii", "replace"), tuple(lines[2:]))


def parse_info(response: Response) -> dict[str, str]:
    """VV, PP or II lines ``KEY:VALUE;S`` -> ``{KEY: VALUE}`` (each line's checksum checked)."""
    response.check()
    info: dict[str, str] = {}
    for n, line in enumerate(response.lines, start=3):
        body, sep, _ = line[:-1].rpartition(b";")
        key, colon, value = body.partition(b":")
        if not sep or not colon or len(line) < 2:
            raise ScipFramingError(f"SCIP {response.command}: line {n} {line!r} is not KEY:VALUE;checksum")
        if checksum(body) != line[-1]:
            _raise_checksum(response.command, n, checksum(body), line[-1])
        info[key.decode("ascii", "replace")] = value.decode("ascii", "replace")
    return info


@dataclass(frozen=True)
class ScanEcho:
    """The fields of an MD/MS/ME/GD/GS/GE echo; ``scans`` is the remaining-scans count in a
    scan's echo (the number requested in the acknowledgement), None for a single scan."""

    command: str
    start: int
    end: int
    cluster: int
    interval: int | None
    scans: int | None
    tag: str | None

    @property
    def chars(self) -> int:
        return 2 if self.command in ("MS", "GS") else 3

    @property
    def intensity(self) -> bool:
        """ME/GE: each step carries a range and an intensity."""
        return self.command in ("ME", "GE")

    @property
    def values(self) -> int:
        """How many ranges the data block holds."""
        return -(-(self.end - self.start + 1) // max(self.cluster, 1))


def parse_scan_echo(echo: str) -> ScanEcho:
    body, sep, tag = echo.partition(";")
    name = body[:2]
    size = 15 if name in CONTINUOUS else 12 if name in SINGLE else None
    if size is None or len(body) != size or not body[2:].isdigit():
        raise ScipFramingError(f"SCIP: {echo!r} is not the echo of an MD/MS/ME/GD/GS/GE command")
    continuous = size == 15
    return ScanEcho(name, int(body[2:6]), int(body[6:10]), int(body[10:12]), int(body[12]) if continuous else None,
                    int(body[13:15]) if continuous else None, tag if sep else None)


@dataclass(frozen=True)
class Scan:
    """One scan: the echo's fields, the sensor's 24-bit ``timestamp_ms`` (at step 0 of the
    scan), the raw ranges in mm (uint32; on the UTM-30LX values below 20 are error codes), and
    for ME/GE the intensities (uint32, the sensor's own unit), else None."""

    echo: ScanEcho
    timestamp_ms: int
    ranges_mm: np.ndarray
    intensities: np.ndarray | None = None


def parse_scan(response: Response) -> Scan:
    """An MD/MS/ME scan (status 99) or a GD/GS/GE reply (status 00) -> ``Scan``."""
    echo = parse_scan_echo(response.echo)
    response.check("99" if echo.interval is not None else "00")
    if not response.lines:
        raise ScipFramingError(f"SCIP {echo.command}: the timestamp line is missing (truncated response)")
    stamp = decode(checked_line(response.lines[0], echo.command, 3), 4)
    ranges = decode_array(join_data_lines(response.lines[1:], echo.command, 4), echo.chars)
    per_step = 2 if echo.intensity else 1
    if ranges.size != echo.values * per_step:
        what = "values (a range and an intensity per step)" if echo.intensity else "ranges"
        raise ScipFramingError(f"SCIP {echo.command}: expected {echo.values * per_step} {what} for steps {echo.start}..{echo.end} "
                               f"(cluster {echo.cluster}), got {ranges.size} (truncated block)")
    if echo.intensity:
        return Scan(echo, stamp, ranges[0::2], ranges[1::2])
    return Scan(echo, stamp, ranges)


def parse_time(response: Response) -> int:
    """The sensor's time (24-bit ms) in a TM1 reply."""
    response.check()
    if len(response.lines) != 1:
        raise ScipFramingError(f"SCIP TM1: expected one time line, got {len(response.lines)}")
    return decode(checked_line(response.lines[0], "TM1", 3), 4)


# ------------------------------------------------------------------------------- time


# the sensor's clock (re-exported here: part of the protocol's toolkit)
from services.base.drivers.scip_clock import SensorClock, TimestampUnwrapper  # noqa: E402,F401
