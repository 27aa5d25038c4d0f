"""OpenCR driver: Protocol 2.0 framing against dynamixel_sdk, the parser under fuzzing, odometry
maths, and the driver against the pty emulator (heartbeat, safety on exit, hot-unplug)."""

from __future__ import annotations

import asyncio
import math
import struct
from collections.abc import AsyncIterator

import dynamixel_sdk as dxl
import pytest
from hypothesis import given
from hypothesis import strategies as st

from teamd.errors import DeviceDisconnected, DeviceError, DeviceTimeout
from teamd.io.opencr import (
    BURGER_MAX_V_MPS,
    BURGER_MAX_W_RADPS,
    INST_STATUS,
    DxlPacket,
    DxlParser,
    OpenCR,
    OpenCRSettings,
    WheelOdometry,
    _Arbiter,
    crc16,
    decode_state,
    destuff,
    encode_packet,
    encode_ping,
    encode_read,
    encode_status,
    encode_write,
    quaternion_yaw,
    stuff,
)
from teamd.io.serial_port import LinkSettings
from teamd.sim.emu_opencr import IdealDiffDrive, OpenCREmulator

FAST_LINK = LinkSettings(backoff_initial_s=0.02, backoff_max_s=0.2)


def _settings(**kw: object) -> OpenCRSettings:
    return OpenCRSettings(link=FAST_LINK, reply_timeout_s=0.5, **kw)  # type: ignore[arg-type]


# -- framing: the e-manual examples and dynamixel_sdk byte for byte ---------------------------


def test_crc_check_value_and_emanual_examples() -> None:
    assert crc16(b"123456789") == 0xFEE8
    assert encode_ping(1) == bytes.fromhex("FFFFFD0001030001194E")
    assert encode_read(1, 132, 4) == bytes.fromhex("FFFFFD000107000284000400 1D15".replace(" ", ""))
    assert encode_status(1, 0, bytes.fromhex("A6000000")) == bytes.fromhex(
        "FFFFFD0001080055 00A6000000 8CC0".replace(" ", "")
    )
    assert encode_write(1, 116, struct.pack("<i", 512))[-2:] == bytes.fromhex("CA89")
    assert encode_read(200, 10, 172) == bytes.fromhex("FFFFFD00C80700020A00AC00B62F")


class _CapturePort:
    """Enough of dynamixel_sdk's PortHandler to capture what it writes and feed it a reply."""

    def __init__(self, reply: bytes = b"") -> None:
        self.is_using = False
        self.written = b""
        self._reply = bytearray(reply)

    def clearPort(self) -> None:  # noqa: N802 - the SDK's name
        pass

    def writePort(self, packet: list[int]) -> int:  # noqa: N802 - the SDK's name
        self.written += bytes(packet)
        return len(packet)

    def readPort(self, length: int) -> list[int]:  # noqa: N802 - the SDK's name
        out = list(self._reply[:length])
        del self._reply[:length]
        return out

    def setPacketTimeout(self, _n: int) -> None:  # noqa: N802 - the SDK's name
        pass

    def isPacketTimeout(self) -> bool:  # noqa: N802 - the SDK's name
        return True

    def getBaudRate(self) -> int:  # noqa: N802 - the SDK's name
        return 1_000_000


SDK = dxl.PacketHandler(2.0)


@given(st.binary(min_size=1, max_size=64))
def test_crc_matches_sdk(data: bytes) -> None:
    assert crc16(data) == SDK.updateCRC(0, list(data), len(data))


# Data rich in FF FF FD so that stuffing is exercised.
stuffy = st.lists(st.sampled_from([0xFF, 0xFD, 0x00, 0x12]), min_size=1, max_size=40).map(bytes)


def _sdk_packet(dxl_id: int, instruction: int, params: bytes) -> bytes:
    """The packet dynamixel_sdk means to send, from its own addStuffing and updateCRC.

    Its ``txPacket`` ignores the list ``addStuffing`` returns when stuffing lengthens the
    packet (Python SDK 4.1.0), so it puts the *unstuffed* bytes on the wire in that case; the
    returned list is the packet the protocol asks for.
    """
    packet = [0xFF, 0xFF, 0xFD, 0x00, dxl_id, *struct.pack("<H", len(params) + 3), instruction]
    packet += [*params, 0, 0]
    packet = SDK.addStuffing(packet)
    n = packet[5] | packet[6] << 8
    crc = SDK.updateCRC(0, packet, n + 5)
    return bytes(packet[: n + 5]) + struct.pack("<H", crc)


@given(data=stuffy | st.binary(min_size=1, max_size=40), address=st.integers(0, 0xFFFF))
def test_write_packets_match_sdk(data: bytes, address: int) -> None:
    ours = encode_write(200, address, data)
    params = struct.pack("<H", address) + data
    assert ours == _sdk_packet(200, 0x03, params)
    port = _CapturePort(encode_status(200, 0))
    result, error = SDK.writeTxRx(port, 200, address, len(data), list(data))
    if b"\xff\xff\xfd" not in b"\x03" + params:
        assert port.written == ours  # what the SDK actually writes, when it needs no stuffing
    assert (result, error) == (dxl.COMM_SUCCESS, 0)


@given(data=stuffy | st.binary(min_size=1, max_size=40))
def test_sdk_decodes_our_status_packets(data: bytes) -> None:
    port = _CapturePort(encode_status(200, 0, data))
    raw, result, error = SDK.readTxRx(port, 200, 10, len(data))
    assert port.written == encode_read(200, 10, len(data))
    assert (bytes(raw), result, error) == (data, dxl.COMM_SUCCESS, 0)


def test_ping_matches_sdk() -> None:
    port = _CapturePort(encode_status(200, 0, struct.pack("<HB", 0x5000, 5)))
    model, result, _ = SDK.ping(port, 200)
    assert port.written == encode_ping(200)
    assert (model, result) == (0x5000, dxl.COMM_SUCCESS)


@given(stuffy | st.binary(max_size=60))
def test_stuffing_round_trips(body: bytes) -> None:
    stuffed = stuff(body)
    assert destuff(stuffed) == body
    assert b"\xff\xff\xfd\x00" not in stuffed  # a header never appears inside a packet


# -- parser: chunking, garbage, corruption ---------------------------------------------------

packets = st.lists(
    st.tuples(st.integers(0, 252), st.binary(max_size=30) | stuffy, st.integers(0, 255)),
    min_size=1,
    max_size=6,
)


def _stream(pkts: list[tuple[int, bytes, int]]) -> tuple[bytes, list[DxlPacket]]:
    wire = b"".join(encode_status(i, e, p) for i, p, e in pkts)
    return wire, [DxlPacket(i, INST_STATUS, p, e) for i, p, e in pkts]


@given(pkts=packets, cuts=st.lists(st.integers(0, 400), max_size=10))
def test_parser_any_chunking(pkts: list[tuple[int, bytes, int]], cuts: list[int]) -> None:
    wire, expected = _stream(pkts)
    parser = DxlParser()
    got: list[DxlPacket] = []
    last = 0
    for cut in [*sorted(c % (len(wire) + 1) for c in cuts), len(wire)]:
        got += parser.feed(wire[last:cut])
        last = cut
    assert got == expected
    assert parser.counters.frames == len(expected)
    assert parser.counters.bad_frames == parser.counters.resyncs == 0


@given(garbage=st.binary(max_size=80) | stuffy, pkts=packets)
def test_parser_recovers_after_garbage(garbage: bytes, pkts: list[tuple[int, bytes, int]]) -> None:
    wire, expected = _stream(pkts)
    parser = DxlParser()
    got = parser.feed(garbage + wire)
    assert got[-len(expected) :] == expected


@given(pkts=packets, flip=st.integers(0, 10_000), bit=st.integers(0, 7))
def test_parser_counts_a_corrupted_byte(
    pkts: list[tuple[int, bytes, int]], flip: int, bit: int
) -> None:
    wire, expected = _stream(pkts)
    bad = bytearray(wire)
    bad[flip % len(bad)] ^= 1 << bit
    parser = DxlParser()
    got = parser.feed(bytes(bad) + wire)
    assert got[-len(expected) :] == expected
    assert len(got) < 2 * len(expected)  # the corrupted copy lost at least one packet
    assert parser.counters.bad_frames + parser.counters.resyncs >= 1


@given(st.binary(max_size=600))
def test_parser_never_raises_on_noise(noise: bytes) -> None:
    parser = DxlParser()
    for i in range(0, len(noise), 37):
        parser.feed(noise[i : i + 37])
    good = encode_status(200, 0, b"\x01\x02")
    assert parser.feed(b"\x00" * 8 + good * 2)[-1] == DxlPacket(200, INST_STATUS, b"\x01\x02", 0)


def test_parser_truncated_packet_does_not_swallow_the_next() -> None:
    parser = DxlParser()
    torn = encode_read(200, 10, 172)[:9]  # header, id, length, then the cable was pulled
    good = encode_status(200, 0, b"\xaa")
    assert parser.feed(torn + good) == [DxlPacket(200, INST_STATUS, b"\xaa", 0)]
    assert parser.counters.bad_frames == 1


def test_instruction_packets_parse() -> None:
    parser = DxlParser()
    assert parser.feed(encode_write(200, 150, b"\xff\xff\xfd\x00")) == [
        DxlPacket(200, 0x03, b"\x96\x00\xff\xff\xfd\x00")
    ]


def test_encode_packet_rejects_bad_ids() -> None:
    with pytest.raises(ValueError, match="id"):
        encode_packet(0xFD, 1)


# -- odometry maths ---------------------------------------------------------------------------


def _ticks(rad: float) -> int:
    return round(rad * 4096 / (2 * math.pi))


def test_straight_line_and_turn_in_place() -> None:
    odo = WheelOdometry(use_imu_yaw=False)
    odo.update(0, 0, None, 0, 0.0)
    phi = 1.0 / 0.033  # one metre of wheel travel
    o = odo.update(_ticks(phi), _ticks(phi), None, 1000, 1.0)
    assert o.x_m == pytest.approx(1.0, abs=1e-3)
    assert o.y_m == pytest.approx(0.0, abs=1e-9)
    assert o.v_mps == pytest.approx(1.0, abs=1e-3)
    # Turn in place by +90°: the right wheel forward, the left back, 0.08·π/2 m each.
    arc = 0.08 * math.pi / 2 / 0.033
    o = odo.update(_ticks(phi) - _ticks(arc), _ticks(phi) + _ticks(arc), None, 1500, 1.5)
    assert o.theta_rad == pytest.approx(math.pi / 2, abs=2e-3)
    assert o.x_m == pytest.approx(1.0, abs=1e-3)


@given(
    v=st.floats(-0.2, 0.2),
    w=st.floats(-2.5, 2.5),
    steps=st.integers(5, 60),
)
def test_imu_yaw_odometry_follows_a_constant_twist(v: float, w: float, steps: int) -> None:
    """Sampled at 20 Hz, the midpoint rule tracks the exact arc to well under a millimetre."""
    odo = WheelOdometry()
    dt = 0.05
    half = w * 0.16 / 2
    for k in range(steps + 1):
        t = k * dt
        left, right = (v - half) * t / 0.033, (v + half) * t / 0.033
        o = odo.update(_ticks(left), _ticks(right), math.remainder(w * t, 2 * math.pi), k * 50, t)
    t = steps * dt
    if abs(w) > 1e-6:
        x_true, y_true = v / w * math.sin(w * t), v / w * (1 - math.cos(w * t))
    else:
        x_true, y_true = v * t, 0.0
    assert math.hypot(o.x_m - x_true, o.y_m - y_true) < 2e-3
    assert math.remainder(o.theta_rad - w * t, 2 * math.pi) == pytest.approx(0.0, abs=1e-6)


def test_int32_wrap_and_glitches() -> None:
    odo = WheelOdometry(use_imu_yaw=False)
    top = 2**31 - 10
    odo.update(top, top, None, 0, 0.0)
    o = odo.update(-(2**31) + 10, -(2**31) + 10, None, 50, 0.05)  # 20 ticks forward, wrapped
    assert o.x_m == pytest.approx(20 * 2 * math.pi / 4096 * 0.033, rel=1e-9)
    before = o.x_m
    o = odo.update(10**6, 10**6, None, 100, 0.1)  # an impossible jump: re-baseline
    assert o.x_m == before
    assert odo.rebaselines == 1
    o = odo.update(10**6, 10**6, float("nan"), 150, 0.15)  # NaN yaw never reaches the pose
    assert all(math.isfinite(v) for v in (o.x_m, o.y_m, o.theta_rad, o.v_mps, o.w_radps))


@given(st.floats(-math.pi + 1e-6, math.pi))
def test_quaternion_yaw_round_trip(yaw: float) -> None:
    assert quaternion_yaw(math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)) == pytest.approx(
        yaw, abs=1e-9
    )


def test_decode_state_layouts() -> None:
    raw = bytearray(172)
    struct.pack_into("<I", raw, 0, 1234)
    raw[14 - 10 : 17 - 10] = b"\x00\x01\x00"
    struct.pack_into("<II", raw, 32, 1170, 6000)
    assert decode_state(bytes(raw)).connect_ros2 is True
    node = decode_state(bytes(raw), "node")
    assert (node.micros, node.connect_ros2, node.battery_v) == (0x000100, None, 11.7)
    with pytest.raises(DeviceError, match="172"):
        decode_state(bytes(10))


async def test_arbiter_lets_priority_jump_the_queue() -> None:
    arbiter = _Arbiter()
    order: list[str] = []

    async def use(name: str, priority: bool) -> None:
        async with arbiter.hold(priority):
            order.append(name)
            await asyncio.sleep(0)

    async with arbiter.hold():
        tasks = [asyncio.create_task(use(f"n{i}", False)) for i in range(5)]
        await asyncio.sleep(0)
        tasks.append(asyncio.create_task(use("hb", True)))
        await asyncio.sleep(0)
    await asyncio.gather(*tasks)
    assert order == ["hb", "n0", "n1", "n2", "n3", "n4"]


# -- the driver against the emulator ---------------------------------------------------------


@pytest.fixture
async def emu() -> AsyncIterator[OpenCREmulator]:
    async with OpenCREmulator() as e:
        yield e


async def _stop_and_settle(base: OpenCR, emu: OpenCREmulator) -> None:
    """Stop, and return once the driver holds a sample taken after the wheels stopped."""
    await base.stop()
    await emu.wait_until(lambda: emu.applied == (0.0, 0.0))
    stopped_ms = emu.millis
    while (await base.next_state()).millis <= stopped_ms:
        pass


async def test_drive_and_odometry_match_ground_truth(emu: OpenCREmulator) -> None:
    truth = emu.motion
    assert isinstance(truth, IdealDiffDrive)
    async with OpenCR(emu.port, _settings()) as base:
        assert await base.ping() == (0x5000, 5)
        await base.set_velocity(0.15, 0.6)
        assert emu.commanded == pytest.approx((0.15, 0.6))
        await emu.wait_until(lambda: truth.pose[0] > 0.06)
        await _stop_and_settle(base, emu)
        odom = await base.read_odometry()
        x_true, y_true, th_true = truth.pose
        assert th_true > 0.2
        assert math.hypot(odom.x_m - x_true, odom.y_m - y_true) < 0.01
        assert odom.theta_rad == pytest.approx(th_true, abs=0.01)
        battery = await base.read_battery()
        assert (battery.voltage_v, battery.percent) == (12.0, pytest.approx(83.33))
        state = await base.read_state()
        assert state.torque_enabled
        assert state.connect_ros2
        assert state.device_status == 0
        assert base.counters.bad_frames == 0


async def test_velocity_is_one_24_byte_write_clamped_to_firmware_limits(
    emu: OpenCREmulator,
) -> None:
    async with OpenCR(emu.port, _settings()) as base:
        writes_before = emu.writes.get(150, 0)
        await base.set_velocity(1.0, -9.0)
        assert emu.writes[150] == writes_before + 1
        assert struct.unpack_from("<6i", emu.table, 150) == (21, 0, 0, 0, 0, -263)
        assert emu.commanded == pytest.approx((0.21, -2.63))
        assert (base.max_v_mps, base.max_w_radps) == (BURGER_MAX_V_MPS, BURGER_MAX_W_RADPS)
        with pytest.raises(ValueError, match="finite"):
            await base.set_velocity(float("nan"), 0.0)


async def test_status_error_byte_is_decoded(emu: OpenCREmulator) -> None:
    async with OpenCR(emu.port, _settings()) as base:
        with pytest.raises(DeviceError, match="access error"):
            await base.write_register(0, b"\x01")  # model_number is read-only
        assert await base.read_register(0, 2) == b"\x00\x50"


async def test_exit_stops_and_disables_torque_even_on_error(emu: OpenCREmulator) -> None:
    async def crash() -> None:
        async with OpenCR(emu.port, _settings()) as base:
            await base.set_velocity(0.1, 0.0)
            await emu.wait_until(lambda: emu.applied == pytest.approx((0.1, 0.0)))
            raise RuntimeError("agent crashed")

    with pytest.raises(RuntimeError, match="agent crashed"):
        await crash()
    assert emu.commanded == (0.0, 0.0)
    assert emu.torque_enabled is False


async def _flood(base: OpenCR, seconds: float) -> int:
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    n = 0
    while loop.time() < end:
        jobs = [base.read_register(10, 172) for _ in range(300)]
        jobs += [base.set_velocity(0.05, 0.0) for _ in range(100)]
        await asyncio.gather(*jobs)
        n += len(jobs)
    return n


async def test_heartbeat_is_never_starved_by_a_flood(emu: OpenCREmulator) -> None:
    async with OpenCR(emu.port, _settings()) as base:
        n = await _flood(base, 1.5)
        assert n >= 400  # at least one full batch of 400 queued transactions
        assert emu.watchdog_trips == 0
        assert emu.heartbeat_changes >= 10
        assert emu.max_heartbeat_gap_s < 0.45
        await emu.wait_until(lambda: emu.applied == pytest.approx((0.05, 0.0)))  # still driving
        assert emu.watchdog_trips == 0


async def test_without_heartbeat_the_watchdog_stops_the_robot(emu: OpenCREmulator) -> None:
    # The control for the test above: the emulator's watchdog does bite.
    async with OpenCR(emu.port, _settings(heartbeat_period_s=None)) as base:
        await base.write_register(19, b"\x07")  # one change: the firmware sees a host
        await base.set_velocity(0.1, 0.0)
        await emu.wait_until(lambda: emu.applied == pytest.approx((0.1, 0.0)))
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        await emu.wait_until(lambda: emu.applied == (0.0, 0.0), timeout_s=5.0)
        assert loop.time() - t0 >= 0.35  # the 500 ms watchdog, less the time already driven
        assert emu.watchdog_trips == 1


async def test_timeouts_and_noise_are_counted(emu: OpenCREmulator) -> None:
    async with OpenCR(emu.port, _settings()) as base:
        emu.mute = True
        with pytest.raises(DeviceTimeout):
            await base.ping()
        emu.mute = False
        emu.inject(b"\xff\xff\xfd\x00\xc8\x50\x00\x55garbage" + bytes(range(40)))
        emu.inject(encode_status(200, 0, b"\x00")[:-1] + b"\x00")  # bad CRC
        assert await base.ping() == (0x5000, 5)
        assert base.counters.timeouts >= 1
        assert base.counters.bad_frames + base.counters.resyncs >= 2
        assert base.counters.dropped >= 0


async def test_hot_unplug_reconnects_and_keeps_the_pose(emu: OpenCREmulator) -> None:
    async with OpenCR(emu.stable_port, _settings()) as base:
        await base.set_velocity(0.2, 0.0)
        await emu.wait_until(lambda: emu.applied == pytest.approx((0.2, 0.0)))
        await _stop_and_settle(base, emu)
        before = await base.read_odometry()
        assert before.x_m > 0.0
        emu.unplug()
        await base.wait_disconnected(timeout_s=2.0)
        with pytest.raises(DeviceDisconnected):
            await base.set_velocity(0.1, 0.0)
        with pytest.raises(DeviceDisconnected):
            await base.read_odometry()
        await emu.wait_until(lambda: emu.watchdog_trips == 1)  # the firmware stops by itself
        emu.replug()
        await base.wait_connected(timeout_s=5.0)
        await base.next_state()  # the first sample after a reconnect only re-baselines
        await base.next_state()
        after = await base.read_odometry()
        assert math.hypot(after.x_m - before.x_m, after.y_m - before.y_m) < 1e-3
        await base.set_velocity(0.1, 0.0)
        await emu.wait_until(lambda: emu.applied == pytest.approx((0.1, 0.0)))
        assert base.counters.disconnects == 1
        assert base.counters.reconnects == 1


async def test_open_fails_cleanly_on_a_wrong_device(emu: OpenCREmulator) -> None:
    with pytest.raises(DeviceError, match="model"):
        async with OpenCR(emu.port, _settings(model_number=0x1234)):
            pass
    with pytest.raises(DeviceDisconnected):
        async with OpenCR("/dev/does-not-exist", _settings()):
            pass


async def test_dynamixel_sdk_talks_to_the_emulator(emu: OpenCREmulator) -> None:
    def vendor() -> tuple[object, ...]:
        port = dxl.PortHandler(emu.port.removeprefix("pty:"))
        assert port.openPort()
        try:
            model = SDK.ping(port, 200)
            volts = SDK.read4ByteTxRx(port, 200, 42)
            torque = SDK.write1ByteTxRx(port, 200, 149, 1)
        finally:
            port.closePort()
        return model, volts, torque

    model, volts, torque = await asyncio.to_thread(vendor)
    assert model == (0x5000, dxl.COMM_SUCCESS, 0)
    assert volts == (1200, dxl.COMM_SUCCESS, 0)
    assert torque == (dxl.COMM_SUCCESS, 0)
    assert emu.torque_enabled
