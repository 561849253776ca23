"""The real lidar driver (Hokuyo UTM-30LX, SCIP 2.0) against the byte-level sensor emulator, on
a pseudo-terminal and on loopback TCP: our codec against the bytes documented by Hokuyo (the
SCIP 2.0 specification C-42-03320B and the replies printed in Hokuyo's URG wiki), a hand-built
scan, every parse error naming its problem; the emulator's replies; connect reading the device,
scans equal to what the emulator measured (NaN where nothing returned), the 24-bit clock's wrap,
a corrupted line dropping one scan, an unplugged sensor going quiet and coming back, a laser
fault, QT at close; and the twin's room seen through the whole chain."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import socket
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.runtime.driver import DriverError
from services.base.drivers import scip
from services.base.drivers.hokuyo import HokuyoLidar
from services.base.emulator import STEPS, ScipEmulator
from services.sim.truth import room_ranges

# ---------------------------------------------------------------------------------- the protocol
# Hokuyo's URG wiki (sourceforge.net/p/urgnetwork/wiki/scip_status_en): a URG-04LX's VV and PP replies
WIKI_VV = (b"VV\n00P\nVEND:Hokuyo Automatic Co.,Ltd.;[\nPROD:SOKUIKI Sensor URG-04LX;[\n"
           b"FIRM:3.1.00(18/Jan./2007);`\nPROT:SCIP 2.0;N\nSERI:H0614967;V\n\n")
WIKI_PP = (b"PP\n00P\nMODL:URG-04LX(Hokuyo Automatic Co.,Ltd.);N\nDMIN:20;4\nDMAX:5600;_\nARES:1024;\\\n"
           b"AMIN:44;7\nAMAX:725;o\nAFRT:384;6\nSCAN:600;e\n\n")
# steps 44..46 by hand: 1234 mm ("0CB"), 5432 mm ("1Dh"), error code 1 ("001"); timestamp 16,000,000 ms ("m2@0")
HAND_MD = b"MD0044004601000;x\n99b\nm2@0?\n0CB1Dh001S\n\n"


def test_checksums_and_encodings_are_the_documented_bytes():
    assert scip.encode(1234, 2) == b"CB" and scip.decode(b"CB") == 1234  # the specification's figures 2 and 3
    assert scip.encode(5432, 3) == b"1Dh" and scip.decode(b"1Dh") == 5432  # figures 4 and 5
    assert scip.encode(16_000_000, 4) == b"m2@0" and scip.decode(b"m2@0") == 16_000_000  # figures 6 and 7
    for status, line in ((b"00", b"00P"), (b"99", b"99b"), (b"0E", b"0Ee"), (b"02", b"02R")):  # as sensors send them
        assert bytes([scip.checksum(status)]) == line[2:]
    assert scip.parse_info(scip.split_response(WIKI_VV, "VV")) == {
        "VEND": "Hokuyo Automatic Co.,Ltd.", "PROD": "SOKUIKI Sensor URG-04LX", "FIRM": "3.1.00(18/Jan./2007)",
        "PROT": "SCIP 2.0", "SERI": "H0614967"}
    pp = scip.parse_info(scip.split_response(WIKI_PP, "PP"))
    assert pp["MODL"] == "URG-04LX(Hokuyo Automatic Co.,Ltd.)" and pp["ARES"] == "1024" and pp["SCAN"] == "600"
    assert scip.continuous_scan(0, 1080) == b"MD0000108001000\n"
    assert scip.continuous_scan(44, 725, cluster=2, interval=1, scans=3, tag="a_1", chars=2) == b"MS0044072502103;a_1\n"
    assert scip.single_scan(0, 1080, tag="x") == b"GD0000108001;x\n" and scip.time_adjust(1) == b"TM1\n"
    assert (scip.scip2(), scip.version(), scip.parameters(), scip.state()) == (b"SCIP2.0\n", b"VV\n", b"PP\n", b"II\n")
    assert (scip.laser_on(), scip.laser_off(), scip.reset()) == (b"BM\n", b"QT\n", b"RS\n")


@settings(max_examples=200, deadline=None)
@given(st.sampled_from([2, 3, 4]), st.data())
def test_encoding_round_trips(chars, data):
    value = data.draw(st.integers(0, (1 << (6 * chars)) - 1))
    assert scip.decode(scip.encode(value, chars), chars) == value
    values = np.array(data.draw(st.lists(st.integers(0, (1 << (6 * chars)) - 1), min_size=1, max_size=1500)))
    block = scip.frame_data(scip.encode_array(values, chars))
    lines = block.split(b"\n")[:-1]
    assert all(len(line) == 65 for line in lines[:-1]) and 2 <= len(lines[-1]) <= 65
    assert np.array_equal(scip.decode_array(scip.join_data_lines(lines, "MD", 4), chars), values)


def test_a_hand_built_scan_parses_to_its_ranges_and_timestamp():
    scan = scip.parse_scan(scip.split_response(HAND_MD))
    assert scan.echo == scip.ScanEcho("MD", 44, 46, 1, 0, 0, "x")
    assert scan.timestamp_ms == 16_000_000 and scan.ranges_mm.tolist() == [1234, 5432, 1]
    ranges = np.arange(STEPS) * 50 + 20  # a full UTM-30LX scan: 50 lines of 64 characters and one of 43
    data = scip.frame_data(scip.encode_array(ranges, 3))
    full = scip.parse_scan(scip.split_response(b"MD0000108001000\n99b\n00000\n" + data + b"\n"))
    assert full.timestamp_ms == 0 and np.array_equal(full.ranges_mm, ranges) and data.count(b"\n") == 51


def test_range_and_intensity_scans_parse_to_both():
    pairs = np.array([1234, 800, 5432, 1600, 1, 0])  # (range mm, intensity) per step, 3 characters each
    block = b"ME0044004601000;x\n99b\n" + _line(scip.encode(16_000_000, 4)) + scip.frame_data(scip.encode_array(pairs, 3)) + b"\n"
    scan = scip.parse_scan(scip.split_response(block))
    assert scan.echo.command == "ME" and scan.echo.intensity and scan.echo.tag == "x"
    assert scan.ranges_mm.tolist() == [1234, 5432, 1] and scan.intensities.tolist() == [800, 1600, 0]
    assert scip.continuous_scan(0, 1080, intensity=True) == b"ME0000108001000\n"
    assert scip.single_scan(0, 1080, intensity=True) == b"GE0000108001\n"
    with pytest.raises(scip.ScipError, match="with intensity"):
        scip.single_scan(0, 1080, chars=2, intensity=True)
    short = b"ME0044004601000\n99b\n" + _line(scip.encode(5, 4)) + scip.frame_data(scip.encode_array(pairs[:5], 3)) + b"\n"
    with pytest.raises(scip.ScipFramingError, match="expected 6 values"):
        scip.parse_scan(scip.split_response(short))


def _line(data: bytes) -> bytes:
    return data + bytes([scip.checksum(data)]) + b"\n"


def test_every_error_names_its_problem():
    with pytest.raises(scip.ScipChecksumError, match=r"MD: line 4 checksum 'T', expected 'S'"):
        scip.parse_scan(scip.split_response(HAND_MD.replace(b"001S", b"001T")))
    with pytest.raises(scip.ScipChecksumError, match="MD: line 3 checksum '!', expected '\\?'"):
        scip.parse_scan(scip.split_response(HAND_MD.replace(b"m2@0?", b"m2@0!")))
    with pytest.raises(scip.ScipChecksumError, match="MD: line 2 checksum"):
        scip.split_response(HAND_MD.replace(b"99b", b"99c"))
    with pytest.raises(scip.ScipFramingError, match=r"expected 3 ranges for steps 44\.\.46 \(cluster 1\), got 2"):
        scip.parse_scan(scip.split_response(b"MD0044004601000;x\n99b\nm2@0?\n0CB1Dh" + bytes([scip.checksum(b"0CB1Dh")]) + b"\n\n"))
    short = scip.frame_data(scip.encode_array(np.arange(30), 3)).split(b"\n")  # 90 characters: 64 + 26
    with pytest.raises(scip.ScipFramingError, match="line 4 has 26 data characters.*truncated block"):
        scip.join_data_lines([short[1], short[0]], "MD", 4)
    with pytest.raises(scip.ScipFramingError, match="does not end with LF LF"):
        scip.split_response(HAND_MD[:-1])
    with pytest.raises(scip.ScipFramingError, match="the timestamp line is missing"):
        scip.parse_scan(scip.split_response(b"MD0044004601000\n99b\n\n"))
    with pytest.raises(scip.ScipStatusError, match=r"status 'Zz' \(unknown status code\)") as unknown:
        scip.parse_scan(scip.split_response(b"GD0000108001\nZzD\n\n"))
    assert unknown.value.code == "Zz" and unknown.value.command == "GD0000108001"
    with pytest.raises(scip.ScipStatusError, match=r"MD0000108001000: status '50' \(hardware trouble"):
        scip.parse_scan(scip.split_response(b"MD0000108001000\n50U\n\n"))
    with pytest.raises(scip.ScipStatusError, match="laser malfunction"):
        scip.split_response(b"BM\n01Q\n\n").check()
    with pytest.raises(scip.ScipFramingError, match="expected the echo 'VV', got 'PP'"):
        scip.split_response(WIKI_PP, "VV")
    with pytest.raises(scip.ScipFramingError, match="line 3 .* is not KEY:VALUE;checksum"):
        scip.parse_info(scip.split_response(b"VV\n00P\nnonsense\n\n"))
    with pytest.raises(scip.ScipError, match="does not fit in 2 characters"):
        scip.encode(4096, 2)
    with pytest.raises(scip.ScipError, match="tag 'no;semicolons'"):
        scip.laser_on(tag="no;semicolons")


def test_the_timestamp_unwraps_and_the_clock_follows_the_drift():
    unwrap = scip.TimestampUnwrapper()
    raw = [2**24 - 50, 2**24 - 25, 0, 25, 10, 2**24 - 1, 50]  # a wrap, a small step back, a late pre-wrap value
    assert [unwrap.unwrap(t) for t in raw] == [2**24 - 50, 2**24 - 25, 2**24, 2**24 + 25, 2**24 + 10, 2**24 - 1, 2**24 + 50]
    with pytest.raises(scip.ScipError, match="outside 0..16777215"):
        unwrap.unwrap(2**24)
    rng = np.random.default_rng(1)
    clock, offset_ns, drift = scip.SensorClock(window=400), 1_700_000_000_000_000_000, 1e-4  # the sensor 100 ppm slow
    clock.add_sync(0, offset_ns - 2_000_000, offset_ns + 2_100_000)  # a slow exchange ...
    clock.add_sync(0, offset_ns - 400_000, offset_ns + 400_000)  # ... and a quick one: it wins
    errors, last = [], 0
    for k in range(4000):  # 100 s of scans
        sensor_ms = 25 * k
        true_ns = offset_ns + int(sensor_ms * 1e6 * (1 + drift))
        arrival = true_ns + 27_000_000 + int(rng.exponential(2e6))  # the scan, the transfer, then jitter
        stamp = clock.stamp_ns(sensor_ms, arrival)
        assert last < stamp <= arrival
        errors.append(stamp - true_ns)
        last = stamp
    assert max(abs(e) for e in errors) < 2_000_000  # 10 ms of drift over the run, followed to within 2 ms


# ---------------------------------------------------------------------------------- the emulator
class RawHost:
    """A host that writes bytes to the emulator and reads whole responses, without the driver."""

    def __init__(self, port: str) -> None:
        if port.startswith("tcp://"):
            host, _, number = port.removeprefix("tcp://").rpartition(":")
            self._socket = socket.create_connection((host, int(number)), timeout=2.0)
            self._serial = None
        else:
            import serial

            self._serial, self._socket = serial.Serial(port, timeout=2.0), None
        self._buffer = bytearray()

    def send(self, text: str) -> None:
        data = (text + "\n").encode()
        self._serial.write(data) if self._serial else self._socket.sendall(data)

    def response(self) -> scip.Response:
        deadline = time.monotonic() + 2.0
        while (end := self._buffer.find(b"\n\n")) < 0:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no whole response; have {bytes(self._buffer[:60])!r}")
            self._buffer += self._serial.read(max(1, self._serial.in_waiting)) if self._serial else self._socket.recv(65536)
        block = bytes(self._buffer[: end + 2])
        del self._buffer[: end + 2]
        return scip.split_response(block)

    def request(self, text: str) -> scip.Response:
        self.send(text)
        return self.response()

    def close(self) -> None:
        (self._serial or self._socket).close()


TRANSPORTS = ["pty", "tcp://127.0.0.1:0"]


@pytest.fixture(params=TRANSPORTS, ids=["pty", "tcp"])
def transport(request) -> str:
    return request.param


def room(seed: int = 0) -> np.ndarray:
    """1081 ranges (m) with no return on every 37th beam."""
    ranges = np.random.default_rng(seed).uniform(0.05, 29.0, STEPS)
    ranges[::37] = np.nan
    return ranges


def _sent_mm(ranges_m: np.ndarray) -> np.ndarray:
    """What a UTM-30LX sends for these ranges: mm, error code 1 for no return, 4 below DMIN (23 mm)."""
    mm = np.round(np.nan_to_num(ranges_m, nan=-1.0) * 1000).astype(np.int64)
    return np.where(np.isnan(ranges_m), 1, np.where(mm < 23, 4, mm))


def test_the_emulator_answers_as_the_specification_says(transport):
    with ScipEmulator(lambda: room(), listen=transport) as emulator:
        host = RawHost(emulator.port)
        try:
            assert host.request("SCIP2.0").status == "0E"  # already in SCIP 2.0, as a real sensor answers
            assert scip.parse_info(host.request("PP")) == emulator.parameters
            assert host.request("GD0000108001").status == "10"  # the laser is off
            assert host.request("BM").status == "00" and host.request("BM").status == "02"
            single = scip.parse_scan(host.request("GD0000108001;one"))
            assert single.echo.tag == "one" and single.ranges_mm.tolist() == _sent_mm(room()).tolist()
            assert [host.request(c).status for c in ("MD0000200001000", "MD0100005001000", "MDx000108001000", "MD00001080010",
                                                     "TM1", "TM3", "XX")] == ["04", "05", "01", "0C", "04", "01", "0E"]
            assert host.request("MS0000108003103;few").status == "00"  # 3 scans, every second one, clusters of 3
            scans = [scip.parse_scan(host.response()) for _ in range(3)]
            assert [s.echo.scans for s in scans] == [2, 1, 0] and {s.echo.tag for s in scans} == {"few"}
            clustered = np.minimum.reduceat(np.where(_sent_mm(room()) < 20, 10**6, _sent_mm(room())), np.arange(0, STEPS, 3))
            assert np.array_equal(scans[0].ranges_mm, np.where(clustered > 4095, 0, clustered))
            assert 40 <= scans[1].timestamp_ms - scans[0].timestamp_ms < 1000  # every second 25 ms scan
            assert emulator.wait_until(lambda: not emulator.scanning, 1.0) and not emulator.laser
            assert host.request("TM0").status == "00" and host.request("QT").status == "0E"  # the adjust mode refuses
            assert scip.parse_time(host.request("TM1")) <= emulator.sensor_ms()
            assert host.request("TM2").status == "00" and host.request("QT;" + "x" * 17).status == "0G"
        finally:
            host.close()


# ---------------------------------------------------------------------------------- the driver
@pytest.fixture
def emulator(transport):
    with ScipEmulator(lambda: room(), listen=transport) as emu:
        yield emu


@pytest.fixture
async def lidar(emulator):
    driver = HokuyoLidar(port=emulator.port, reconnect_s=0.2)
    await driver.connect()
    try:
        yield driver
    finally:
        await driver.close()


async def _scans(lidar: HokuyoLidar, n: int, timeout_s: float = 2.0) -> list:
    return [await lidar.next_scan(timeout_s) for _ in range(n)]


async def _until_quiet(lidar: HokuyoLidar, quiet_s: float = 0.3, within_s: float = 3.0) -> None:
    """Until ``next_scan`` times out (what the service reports as the lidar quiet)."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            await lidar.next_scan(quiet_s)
        except TimeoutError:
            return
    pytest.fail(f"the lidar still sends scans after {within_s} s")


def _assert_matches(scan, ranges_m: np.ndarray) -> None:
    assert scan.ranges_m.shape == (STEPS,) and scan.ranges_m.dtype == np.float32
    expected = np.where((ranges_m >= 0.023) & (ranges_m <= 60.0), ranges_m, np.nan)  # below DMIN: an error code, NaN
    assert np.array_equal(np.isnan(scan.ranges_m), np.isnan(expected))
    assert np.nanmax(np.abs(scan.ranges_m - expected)) <= 1e-3


async def test_connect_reads_the_device_and_the_scans_are_what_it_measured(emulator, lidar):
    assert (lidar.model, lidar.serial_number, lidar.firmware) == ("UTM-30LX", "H0000001", "1.1.8(emulated)")
    assert lidar.parameters["ARES"] == "1440" and lidar.state["STAT"] == "Sensor works well."
    assert emulator.commands[:3] == ["SCIP2.0", "QT", "VV"] and emulator.commands[-1] == "MD0000108001000"
    scans = await _scans(lidar, 8)
    for scan in scans:
        _assert_matches(scan, room())
    first = scans[0]
    assert math.isclose(first.angle_min_rad, -0.75 * math.pi) and math.isclose(first.angle_increment_rad, 2 * math.pi / 1440)
    assert (first.frame_id, first.range_min_m, first.range_max_m, first.scan_time_s) == ("lidar", 0.023, 60.0, 0.025)
    assert all(b.sequence > a.sequence and b.stamp_ns > a.stamp_ns for a, b in zip(scans, scans[1:]))
    assert 0 <= time.time_ns() - scans[-1].stamp_ns < 1_000_000_000  # sensor time mapped onto the host's
    await lidar.close()
    assert emulator.wait_until(lambda: not emulator.scanning, 1.0) and emulator.commands[-1] == "QT" and not emulator.laser


async def test_with_intensities_the_driver_scans_with_me_and_reports_them(transport):
    strength = (np.arange(STEPS) * 37) % 4000
    emulator = ScipEmulator(room, listen=transport, intensities=lambda: strength).start()
    lidar = HokuyoLidar(port=emulator.port, reconnect_s=0.2, intensities=True)
    try:
        await lidar.connect()
        scan = await lidar.next_scan(2.0)
        assert emulator.commands[-1] == "ME0000108001000"
        _assert_matches(scan, room())
        assert scan.intensities is not None and np.array_equal(scan.intensities, strength.astype(np.float32))
    finally:
        await lidar.close()
        emulator.stop()


async def test_the_sensor_clock_wraps_without_a_jump(transport):
    with ScipEmulator(lambda: room(), listen=transport, start_ms=2**24 - 400) as emulator:
        async with HokuyoLidar(port=emulator.port) as lidar:
            scans = [await lidar.next_scan(2.0)]
            while (emulator.sensor_ms() > 2**23 or len(scans) < 30) and len(scans) < 200:
                scans.append(await lidar.next_scan(2.0))
        assert emulator.sensor_ms() < 2**23  # the sensor's clock wrapped meanwhile
    steps_ms = np.diff([s.stamp_ns for s in scans]) / 1e6
    assert steps_ms.min() > 0 and steps_ms.max() < 1000  # no 4.66 h jump, back or forth, at the wrap
    assert 0 <= time.time_ns() - scans[-1].stamp_ns < 1_000_000_000


async def test_a_corrupted_line_drops_one_scan(emulator, lidar):
    await lidar.next_scan(2.0)
    emulator.corrupt_next()
    async with asyncio.timeout(2.0):
        while lidar.stats["checksum_errors"] == 0:
            await lidar.next_scan(1.0)
    for scan in await _scans(lidar, 3):
        _assert_matches(scan, room())
    assert lidar.stats["checksum_errors"] == 1 and lidar.stats["link_losses"] == 0 and lidar.stats["reconnects"] == 0


async def test_an_unplugged_lidar_goes_quiet_and_comes_back(emulator, lidar):
    await lidar.next_scan(2.0)
    emulator.unplug()
    await _until_quiet(lidar)
    assert lidar.stats["link_losses"] == 1
    emulator.replug()
    _assert_matches(await lidar.next_scan(3.0), room())
    assert lidar.stats["reconnects"] == 1 and emulator.scanning


async def test_a_laser_fault_is_a_lost_lidar_until_it_clears(emulator, lidar):
    await lidar.next_scan(2.0)
    emulator.laser_fault()
    await _until_quiet(lidar)
    assert lidar.stats["status_errors"] == 1 and lidar.stats["link_losses"] == 1
    emulator.laser_fault(False)
    _assert_matches(await lidar.next_scan(3.0), room())
    assert lidar.stats["reconnects"] == 1


async def test_a_sensor_left_scanning_and_in_adjust_mode_is_taken_over(emulator):
    host = RawHost(emulator.port)  # a process that crashed: MD running, then TM0, never QT nor TM2
    host.send("MD0000108001000")
    assert emulator.wait_until(lambda: emulator.scans_sent >= 2, 1.0)
    host.send("TM0")
    assert emulator.wait_until(lambda: "TM0" in emulator.commands, 1.0)
    host.close()
    if emulator.port.startswith("tcp://"):  # the sensor saw that host go
        assert emulator.wait_until(lambda: not emulator.host_connected, 1.0)
    async with HokuyoLidar(port=emulator.port) as lidar:
        _assert_matches(await lidar.next_scan(2.0), room())
    assert emulator.commands[2:6] == ["SCIP2.0", "QT", "TM2", "QT"]


async def test_connect_refuses_with_the_reason(emulator):
    with pytest.raises(DriverError, match="cannot open /dev/nonexistent"):
        await HokuyoLidar(port="/dev/nonexistent").connect()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    with pytest.raises(DriverError, match=f"cannot connect to tcp://127.0.0.1:{free}"):
        await HokuyoLidar(port=f"tcp://127.0.0.1:{free}").connect()
    emulator.parameters["MODL"], emulator.version["PROD"] = "URG-04LX", "SOKUIKI Sensor URG-04LX"
    with pytest.raises(DriverError, match="is a 'URG-04LX', not a UTM-30LX"):
        await HokuyoLidar(port=emulator.port).connect()


class SimTime:
    """A clock like the twin's: it started at 0 when the test did."""

    def __init__(self) -> None:
        self._origin_ns = time.monotonic_ns()

    def now_ns(self) -> int:
        return time.monotonic_ns() - self._origin_ns


async def test_the_twins_room_through_the_emulator_and_the_driver():
    from common.robot import ROBOT
    from services.sim.scene import make_scene
    from services.sim.sensors import LidarCaster
    from services.sim.twin import Twin

    twin = Twin(make_scene(0))  # the twin's own view, noise off, computed apart from the emulator
    caster = LidarCaster(twin.model, dataclasses.replace(ROBOT.lidar, noise_m=0.0))
    truth = caster.scan(twin.model, twin.data, np.random.default_rng(0))
    clock = SimTime()
    with ScipEmulator(room_ranges(0, noise=False)) as emulator:
        async with HokuyoLidar(port=emulator.port, clock=clock) as lidar:
            scans = await _scans(lidar, 3)
    assert all(0 <= clock.now_ns() - scan.stamp_ns < 1_000_000_000 for scan in scans)  # stamps in the clock's time
    assert math.isclose(scans[0].angle_min_rad, caster.angle_min) and math.isclose(scans[0].angle_increment_rad, caster.angle_increment)
    for scan in scans:
        _assert_matches(scan, truth.astype(np.float64))
