"""Pozyx driver: command strings against pypozyx, the parsers under fuzzing, and the driver
against the pty emulator (UWBRange at 20 Hz, settings, remote ranging, faults, hot-unplug)."""

from __future__ import annotations

import asyncio
import math
import struct
from collections.abc import AsyncIterator
from dataclasses import dataclass

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pypozyx import DeviceRange, NetworkID, PozyxSerial, SingleRegister, UWBSettings
from pypozyx.structures.generic import Data

from teamd.errors import ConfigError, DeviceDisconnected, DeviceError, DeviceTimeout
from teamd.io.base import RangingRadio, UwbSettings
from teamd.io.pozyx import (
    ALL_UWB_CHANNELS,
    DEFAULT_UWB,
    UWB_PLEN_CODES,
    LinkSettings,
    Pozyx,
    PozyxCommand,
    PozyxCommandParser,
    PozyxReply,
    PozyxReplyParser,
    PozyxSettings,
    RangeInfo,
    UwbConfig,
    _probe_who_am_i,
    decode_range_info,
    decode_uwb_settings,
    describe_error,
    encode_function,
    encode_range_info,
    encode_read,
    encode_uwb_settings,
    encode_write,
    pozyx_port_candidates,
)
from teamd.sim.emu_opencr import OpenCREmulator
from teamd.sim.emu_pozyx import PozyxEmulator

ME, PEER_A, PEER_B, GONE = 0x6001, 0x6002, 0x6003, 0x6009
FAST_LINK = LinkSettings(backoff_initial_s=0.02, backoff_max_s=0.2)


def _settings(**kw: object) -> PozyxSettings:
    return PozyxSettings(link=FAST_LINK, reply_timeout_s=0.5, **kw)  # type: ignore[arg-type]


# -- pypozyx's command strings and reply handling ----------------------------------------------


class _FakeSerial:
    """Captures what pypozyx writes; answers each exchange with the next queued reply line."""

    def __init__(self, replies: list[bytes] | None = None) -> None:
        self.written: list[bytes] = []
        self.replies = list(replies or [])

    def write(self, data: bytes) -> int:
        self.written.append(data)
        return len(data)

    def readline(self) -> bytes:
        return self.replies.pop(0) if self.replies else b""


def _pypozyx(replies: list[bytes] | None = None) -> tuple[PozyxSerial, _FakeSerial]:
    lib = PozyxSerial.__new__(PozyxSerial)  # skip opening a port
    fake = _FakeSerial(replies)
    lib.ser = fake
    lib.print_output = False
    lib.suppress_warnings = True
    return lib, fake


def _line(payload: bytes) -> bytes:
    return b"D," + payload.hex().encode() + b"\r\n"


@given(address=st.integers(0, 0xFF), n=st.integers(1, 28))
def test_read_command_matches_pypozyx(address: int, n: int) -> None:
    lib, fake = _pypozyx([_line(bytes(n))])
    lib.regRead(address, Data([0] * n))
    # pypozyx follows a read of exactly 28 bytes with an empty "R,xx,0" chunk; we send none.
    assert [w for w in fake.written if not w.endswith(b",0\r")] == [encode_read(address, n)]


@given(address=st.integers(0, 0xFF), data=st.binary(min_size=1, max_size=28))
def test_write_command_matches_pypozyx(address: int, data: bytes) -> None:
    lib, fake = _pypozyx()
    lib.regWrite(address, Data(list(data)))
    assert fake.written == [encode_write(address, data)]
    assert PozyxCommandParser().feed(fake.written[0]) == [PozyxCommand("W", address, data, 0)]


@given(function=st.integers(0xB0, 0xC8), params=st.binary(max_size=14), n_return=st.integers(0, 27))
def test_function_command_matches_pypozyx(function: int, params: bytes, n_return: int) -> None:
    lib, fake = _pypozyx([_line(b"\x01" + bytes(n_return))])
    status = lib.regFunction(function, Data(list(params)), Data([0] * n_return))
    assert fake.written == [encode_function(function, params, n_return)]
    assert status == 1
    assert PozyxCommandParser().feed(fake.written[0]) == [
        PozyxCommand("F", function, params, n_return + 1)
    ]


def test_examples_from_the_hardware_notes() -> None:
    assert encode_read(0x00, 1) == b"R,00,1\r"
    assert encode_write(0x1A, b"\x12\x34") == b"W,1a,1234\r"
    assert encode_function(0xB0, b"", 0) == b"F,b0,,1\r"
    assert encode_function(0xB5, struct.pack("<H", 0x6E66), 0) == b"F,b5,666e,1\r"
    assert encode_function(0xC7, struct.pack("<H", 0x6E66), 10) == b"F,c7,666e,11\r"


def test_pypozyx_decodes_our_range_and_settings_replies() -> None:
    info = RangeInfo(123456, 3210, -79)
    replies = [
        _line(b"\x00"),
        _line(b"\x01"),
        _line(b"\x10"),
        _line(b"\x01" + encode_range_info(info)),
    ]
    lib, _ = _pypozyx(replies)
    got = DeviceRange()
    assert lib.doRanging(0x6E66, got) == 1
    assert (got.timestamp, got.distance, got.RSS) == (123456, 3210, -79)
    lib, _ = _pypozyx([_line(encode_uwb_settings(DEFAULT_UWB))])
    uwb = UWBSettings()
    lib.getUWBSettings(uwb)
    assert (uwb.channel, uwb.bitrate, uwb.prf, uwb.plen, uwb.gain_db) == (5, 0, 2, 0x08, 11.5)


# -- parsers -------------------------------------------------------------------------------------

payloads = st.lists(st.binary(min_size=1, max_size=28), min_size=1, max_size=8)


@given(items=payloads, cuts=st.lists(st.integers(0, 600), max_size=12))
def test_reply_parser_any_chunking(items: list[bytes], cuts: list[int]) -> None:
    wire = b"".join(_line(p) for p in items)
    parser = PozyxReplyParser()
    got: list[PozyxReply] = []
    last = 0
    for cut in [*sorted(c % (len(wire) + 1) for c in cuts), len(wire)]:
        got += parser.feed(wire[last:cut])
        last = cut
    assert [r.payload for r in got] == items
    assert (parser.counters.frames, parser.counters.bad_frames) == (len(items), 0)


@given(garbage=st.binary(max_size=120), items=payloads)
def test_reply_parser_recovers_after_garbage(garbage: bytes, items: list[bytes]) -> None:
    parser = PozyxReplyParser()
    got = parser.feed(garbage + b"".join(_line(p) for p in items))
    assert [r.payload for r in got[-len(items) :]] == items


@given(st.binary(max_size=800))
def test_reply_parser_never_raises_and_counts(noise: bytes) -> None:
    parser = PozyxReplyParser()
    for i in range(0, len(noise), 41):
        parser.feed(noise[i : i + 41])
    c = parser.counters
    assert c.frames + c.bad_frames <= noise.count(b"\n")
    assert parser.feed(b"\n" + _line(b"\x43")) == [PozyxReply(b"\x43")]


def test_reply_parser_counts_bad_lines() -> None:
    parser = PozyxReplyParser()
    assert parser.feed(b"D,0\r\nX,12\r\nD,zz\r\nD,4\x00D,43\r\n") == [PozyxReply(b"\x43")]
    assert (parser.counters.bad_frames, parser.counters.resyncs) == (3, 1)
    assert parser.feed(b"D," + b"00" * 400) == []
    assert parser.counters.resyncs == 2  # an overlong line is dropped, not buffered forever


@given(st.lists(st.binary(max_size=40), max_size=6), st.binary(max_size=60))
def test_command_parser_never_raises(lines: list[bytes], noise: bytes) -> None:
    parser = PozyxCommandParser()
    parser.feed(noise + b"\r".join(lines))
    assert parser.feed(b"\r" + encode_read(0x1C, 4)) == [PozyxCommand("R", 0x1C, b"", 4)]


uwb_settings = st.builds(
    UwbSettings,
    st.sampled_from(ALL_UWB_CHANNELS),
    st.sampled_from([0, 1, 2]),
    st.sampled_from([1, 2]),
    st.sampled_from(UWB_PLEN_CODES),
    st.integers(0, 67).map(lambda g2: g2 / 2.0),
)


@given(uwb_settings)
def test_uwb_settings_round_trip(settings: UwbSettings) -> None:
    raw = encode_uwb_settings(settings)
    assert decode_uwb_settings(raw) == settings
    lib, _ = _pypozyx([_line(raw)])
    theirs = UWBSettings()
    lib.getUWBSettings(theirs)
    assert (theirs.channel, theirs.bitrate, theirs.prf, theirs.plen, theirs.gain_db) == (
        settings.channel, settings.bitrate, settings.prf, settings.plen, settings.gain_db,
    )  # fmt: skip


def test_uwb_codec_rejects_bad_values() -> None:
    with pytest.raises(ConfigError, match=r"channel 6 .*plen 0x99"):
        encode_uwb_settings(UwbSettings(6, 0, 2, 0x99, 11.5))
    with pytest.raises(DeviceError, match="invalid UWB settings"):
        decode_uwb_settings(bytes((9, 0x80, 0x08, 23)))
    with pytest.raises(ValueError, match="extra"):
        UwbConfig.model_validate({"chanel": 5})
    with pytest.raises(DeviceError, match="10 bytes"):
        decode_range_info(b"\x00")


def test_error_codes_are_described() -> None:
    assert (
        describe_error(0x12) == "0x12 (ranging timed out waiting for the first reply (RTIMEOUT1))"
    )
    assert "unknown" in describe_error(0x77)


@dataclass
class _Port:
    device: str
    vid: int | None = None
    manufacturer: str | None = None
    product: str | None = None


def test_port_candidates_prefer_labelled_pozyx() -> None:
    ports = [
        _Port("/dev/ttyACM0", 0x0483, "STMicroelectronics", "OpenCR Virtual ComPort"),
        _Port("/dev/ttyUSB0", 0x10C4, "Silicon Labs", "CP2102"),
        _Port("/dev/ttyACM1", 0x0483, "Pozyx Labs", "Pozyx Virtual ComPort"),
    ]
    assert pozyx_port_candidates(ports) == ["/dev/ttyACM1", "/dev/ttyACM0"]


async def test_who_am_i_probe_tells_a_pozyx_from_an_opencr() -> None:
    async with PozyxEmulator() as pozyx, OpenCREmulator() as opencr:
        assert await _probe_who_am_i(pozyx.port, 115200, 0.5)
        assert not await _probe_who_am_i(opencr.port, 115200, 0.2)
        assert not await _probe_who_am_i("/dev/does-not-exist", 115200, 0.2)


# -- the driver against the emulator ---------------------------------------------------------


def _world(a: int, b: int | None = None) -> float | None:
    """Ranges in a toy world: ME-A 3.21 m, ME-B 4.5 m, A-B 2.0 m; GONE is out of sight."""
    table = {(ME, PEER_A): 3.21, (ME, PEER_B): 4.5, (PEER_A, PEER_B): 2.0}
    if b is None:
        a, b = ME, a
    return table.get((a, b)) or table.get((b, a))


@pytest.fixture
async def emu() -> AsyncIterator[PozyxEmulator]:
    async with PozyxEmulator(network_id=ME, range_to=_world, range_between=_world) as e:
        yield e


async def test_uwbrange_ten_samples_at_the_radio_rate(emu: PozyxEmulator) -> None:
    async with Pozyx(emu.port, _settings()) as radio:
        assert radio.own_id == ME
        assert radio.firmware_version == 0x13
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        reading = await radio.range(PEER_A, samples=10)
        elapsed = loop.time() - t0
        assert reading is not None
        assert reading.peer_id == PEER_A
        assert (reading.mean_m, reading.spread_m) == (pytest.approx(3.21), pytest.approx(0.0))
        assert reading.n_samples == 10
        assert emu.rangings == 10
        assert elapsed >= 0.9 * 9 / 20.0  # 20 Hz: nine periods after the first
        # the mean instant of the ten exchanges: after the first, before the burst's end, by
        # about half the nine periods between the first and the last
        assert reading.stamp_s - reading.mid_s == pytest.approx(4.5 / 20.0, rel=0.35)
        many = await radio.range_many([PEER_A, PEER_B, GONE], samples=3)
        means = {k: v and v.mean_m for k, v in many.items()}
        assert means == {PEER_A: pytest.approx(3.21), PEER_B: pytest.approx(4.5), GONE: None}


async def test_range_sequence_matches_pypozyx(emu: PozyxEmulator) -> None:
    async with Pozyx(emu.port, _settings()) as radio:
        emu.commands.clear()
        assert await radio.range_once(PEER_B) == 4.5
    ours = [c for c in emu.commands if c != PozyxCommand("R", 0x05, b"", 1)]
    info = encode_range_info(RangeInfo(1, 4500, -79))
    lib, fake = _pypozyx([_line(b"\x00"), _line(b"\x01"), _line(b"\x10"), _line(b"\x01" + info)])
    lib.doRanging(PEER_B, DeviceRange())
    theirs = PozyxCommandParser().feed(b"".join(fake.written))
    assert ours == [c for c in theirs if c != PozyxCommand("R", 0x05, b"", 1)]
    assert [c.address for c in ours] == [0xB5, 0xC7]


async def test_unreachable_peer_is_no_reading_fast(emu: PozyxEmulator) -> None:
    async with Pozyx(emu.port, _settings(max_consecutive_failures=3)) as radio:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        assert await radio.range(GONE, samples=10) is None
        assert loop.time() - t0 < 1.0  # gave up after 3 failures, not 10
        assert radio.error_codes[0x12] == 3
        assert await radio.error_code() == 0x12
        with pytest.raises(DeviceError, match="RTIMEOUT1"):
            await radio.range_once(GONE)
        with pytest.raises(ValueError, match="own id"):
            await radio.range(ME)


async def test_rate_cap_spaces_samples() -> None:
    async with (
        PozyxEmulator(network_id=ME, range_to=_world, ranging_hz=200.0) as emu,
        Pozyx(emu.port, _settings(max_rate_hz=20.0)) as radio,
    ):
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        assert [r for r, _ in await radio._range_samples(PEER_A, 5)] == [3.21] * 5
        assert loop.time() - t0 >= 0.9 * 4 / 20.0


async def test_uwb_settings_check_and_write(emu: PozyxEmulator) -> None:
    team = UwbConfig(channel=2, gain_db=15.0)
    with pytest.raises(ConfigError) as err:
        async with Pozyx(emu.port, _settings(uwb=team)):
            pass
    assert "channel=5" in str(err.value)
    assert "channel=2" in str(err.value)  # both settings named
    async with Pozyx(emu.port, _settings(uwb=team, uwb_policy="write")) as radio:
        assert await radio.settings() == team.to_settings()
        assert await radio.check_settings(team.to_settings()) == team.to_settings()
        await radio.write_settings(DEFAULT_UWB)
        assert emu.registers[0x1C:0x20] == encode_uwb_settings(DEFAULT_UWB)
        await radio.set_network_id(0x6010)
        assert (radio.own_id, emu.network_id) == (0x6010, 0x6010)


async def test_remote_ranging_and_settings(emu: PozyxEmulator) -> None:
    async with Pozyx(emu.port, _settings(remote_timeout_s=0.3)) as radio:
        reading = await radio.remote_range(PEER_A, PEER_B, samples=3)
        assert reading is not None
        assert (reading.mean_m, reading.n_samples) == (pytest.approx(2.0), 3)
        assert reading.mid_s < reading.stamp_s
        assert await radio.remote_settings(PEER_A) == DEFAULT_UWB
        assert await radio.remote_range(PEER_A, GONE, samples=3) is None
        assert await radio.remote_range(GONE, PEER_A, samples=2, timeout_s=5.0) is None


async def test_hung_radio_and_line_noise(emu: PozyxEmulator) -> None:
    async with Pozyx(emu.port, _settings()) as radio:
        emu.mute = True
        with pytest.raises(DeviceTimeout):
            await radio.read_register(0x00, 1)
        assert await radio.range(PEER_A, samples=2, timeout_s=2.0) is None
        emu.mute = False
        emu.inject(b"\x00\xffjunk D,zz\r\nD,4")
        emu.inject(b"D,0102\r\n")  # a late reply nobody asked for
        reading = await radio.range(PEER_A, samples=3)
        assert reading is not None
        assert reading.mean_m == pytest.approx(3.21)
        c = radio.counters
        assert c.timeouts >= 2
        assert c.bad_frames >= 1
        assert c.dropped >= 1


async def test_hot_unplug_no_reading_then_reconnect(emu: PozyxEmulator) -> None:
    async with Pozyx(emu.stable_port, _settings()) as radio:
        assert await radio.range(PEER_A, samples=2) is not None
        task = asyncio.create_task(radio.range(PEER_A, samples=10))
        await emu.wait_until(lambda: emu.rangings >= 4)
        emu.unplug()
        assert await task is None or (await task).n_samples < 10  # cut short, not crashed
        await radio.wait_disconnected(timeout_s=2.0)
        assert await radio.range(PEER_A, samples=2) is None
        with pytest.raises(DeviceDisconnected):
            await radio.read_register(0, 1)
        await asyncio.sleep(0.3)  # the outage lasts a while: reconnects fail and back off
        emu.replug()
        await radio.wait_connected(timeout_s=5.0)
        reading = await radio.range(PEER_A, samples=2)
        assert reading is not None
        assert reading.mean_m == pytest.approx(3.21)
        assert (radio.counters.disconnects, radio.counters.reconnects) == (1, 1)


async def test_open_fails_with_a_clear_error(emu: PozyxEmulator) -> None:
    emu.registers[0] = 0x42
    with pytest.raises(DeviceError, match="not a Pozyx"):
        async with Pozyx(emu.port, _settings()):
            pass
    with pytest.raises(DeviceDisconnected, match="does-not-exist"):
        async with Pozyx("/dev/does-not-exist", _settings()):
            pass


async def test_pypozyx_talks_to_the_emulator(emu: PozyxEmulator) -> None:
    def vendor() -> tuple[int, int, int, int, tuple[int, ...]]:
        lib = PozyxSerial(emu.port.removeprefix("pty:"), suppress_warnings=True)
        try:
            who, nid, rng = SingleRegister(), NetworkID(), DeviceRange()
            lib.getWhoAmI(who)
            lib.getNetworkId(nid)
            status = lib.doRanging(PEER_A, rng)
            uwb = UWBSettings()
            lib.getUWBSettings(uwb)
        finally:
            lib.ser.close()
        return who.value, nid.id, status, rng.distance, (uwb.channel, uwb.plen)

    assert await asyncio.to_thread(vendor) == (0x43, ME, 1, 3210, (5, 0x08))


async def test_arguments_are_validated() -> None:
    radio = Pozyx("pty:/dev/null")
    with pytest.raises(DeviceError, match="not known"):
        _ = radio.own_id
    with pytest.raises(ValueError, match="samples"):
        await radio.range(PEER_A, samples=0)
    with pytest.raises(ValueError, match=r"0\.\.0xff"):
        encode_read(0x100, 1)
    with pytest.raises(ValueError, match=r"1\.\.28"):
        encode_read(0x00, 29)


class _BrokenExchanges(RangingRadio):
    """A driver whose exchanges come back with values no range can have."""

    def __init__(self, raw: list[tuple[float, float]]) -> None:
        super().__init__(now=lambda: 100.0)
        self.raw = raw

    @property
    def own_id(self) -> int:
        return 1

    async def _range_samples(self, peer_id: int, samples: int) -> list[tuple[float, float]]:
        return self.raw


async def test_samples_no_range_can_have_are_dropped_and_counted() -> None:
    nan, inf = math.nan, math.inf
    radio = _BrokenExchanges(
        [(nan, 1.0), (-0.2, 1.1), (2.0, nan), (inf, 1.2), (2.5, 1.3), (2.7, 1.5)]
    )
    r = await radio.range(PEER_A, samples=6)
    assert r is not None
    assert (r.mean_m, r.n_samples, r.mid_s) == (pytest.approx(2.6), 2, pytest.approx(1.4))
    assert radio.counters.dropped == 4
    radio.raw = [(nan, 1.0), (1.0, inf)]
    assert await radio.range(PEER_A, samples=2) is None  # nothing left: no reading
    assert radio.counters.dropped == 6
