"""The wire: key expressions, schemas, and the drop reasons for every kind of bad input."""

from __future__ import annotations

import contextlib
import math

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from teamd.errors import WireError
from teamd.grid import decode_tile, encode_tile
from teamd.wire import (
    MAX_PAYLOAD,
    MAX_ROBOT_ID,
    MAX_TILE_BYTES,
    MAX_TILE_INDEX,
    SCHEMA_VERSION,
    DropCounter,
    DropReason,
    InvalidMessage,
    KeyKind,
    Keys,
    Message,
    OdomMsg,
    ParsedKey,
    PoseMsg,
    RangeObs,
    RangesMsg,
    StatusMsg,
    TeamStateMsg,
    TileMsg,
    TileRequest,
    decode,
    encode,
    parse_tile_id,
    tile_id,
    try_decode,
)

KEYS = Keys("lava")
COV = (0.01, 0.001, 0.0, 0.001, 0.02, 0.0, 0.0, 0.0, 0.003)

# ------------------------------------------------------------------------------ strategies

robot_ids = st.integers(0, MAX_ROBOT_ID)
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
non_negative = st.floats(min_value=0.0, max_value=1e6, allow_nan=False, allow_infinity=False)
tile_indices = st.integers(-MAX_TILE_INDEX, MAX_TILE_INDEX)


@st.composite
def covariances(draw: st.DrawFn) -> tuple[float, ...]:
    d0, d1, d2 = draw(non_negative), draw(non_negative), draw(non_negative)
    a, b, c = draw(finite), draw(finite), draw(finite)
    return (d0, a, b, a, d1, c, b, c, d2)


@st.composite
def poses(draw: st.DrawFn) -> PoseMsg:
    return PoseMsg(
        robot=draw(robot_ids),
        t=draw(finite),
        seq=draw(st.integers(0, 2**63 - 1)),
        x=draw(finite),
        y=draw(finite),
        theta=draw(st.floats(-math.pi, math.pi)),
        cov=draw(covariances()),
        source=draw(st.sampled_from(["fix", "odometry", "init"])),
        n_anchors=draw(st.integers(0, 64)),
    )


@st.composite
def tiles(draw: st.DrawFn) -> TileMsg:
    return TileMsg(
        robot=draw(robot_ids),
        t=draw(finite),
        tx=draw(tile_indices),
        ty=draw(tile_indices),
        version=draw(st.integers(0, 2**32)),
        resolution_m=draw(st.floats(0.001, 10.0)),
        tile_cells=draw(st.integers(1, 128)),
        data=draw(st.binary(max_size=MAX_TILE_BYTES)),  # opaque to the wire (teamd.grid's)
    )


@st.composite
def ranges(draw: st.DrawFn) -> RangesMsg:
    robot = draw(robot_ids)
    peers = draw(st.lists(robot_ids.filter(lambda p: p != robot), unique=True, max_size=8))
    window = draw(st.integers(0, 10**6))
    anchors = [
        RangeObs(
            peer=p,
            mean_m=draw(non_negative),
            spread_m=draw(non_negative),
            n=draw(st.integers(1, 100)),
        )
        for p in peers
    ]
    odom = window > 0 and draw(st.booleans())
    return RangesMsg(
        robot=robot,
        t=draw(finite),
        window=window,
        anchors=anchors,
        x=draw(finite),
        y=draw(finite),
        theta=draw(finite),
        cov=draw(st.one_of(st.none(), covariances())),
        odom_increment=(draw(finite), draw(finite), draw(finite)) if odom else None,
        odom_cov=draw(covariances()) if odom else None,
        odom_from_window=draw(st.integers(0, window - 1)) if odom else None,
    )


names = st.from_regex(r"[A-Za-z0-9_.:-]{1,64}", fullmatch=True)


@st.composite
def statuses(draw: st.DrawFn) -> StatusMsg:
    return StatusMsg(
        robot=draw(robot_ids),
        t=draw(finite),
        state=draw(st.from_regex(r"[a-z][a-z0-9_]{0,31}", fullmatch=True)),
        window=draw(st.one_of(st.none(), st.integers(0, 10**6))),
        battery_v=draw(st.one_of(st.none(), non_negative)),
        battery_pct=draw(st.one_of(st.none(), st.floats(0.0, 100.0))),
        anchors=tuple(draw(st.lists(robot_ids, max_size=5))),
        drops=draw(st.dictionaries(names, st.integers(0, 2**40), max_size=8)),
        counters=draw(st.dictionaries(names, st.integers(0, 2**40), max_size=8)),
    )


@st.composite
def requests(draw: st.DrawFn) -> TileRequest:
    have = draw(
        st.dictionaries(
            st.tuples(tile_indices, tile_indices).map(lambda t: tile_id(*t)),
            st.integers(0, 2**32),
            max_size=20,
        )
    )
    return TileRequest(robot=draw(robot_ids), have=have)


messages = st.one_of(poses(), tiles(), ranges(), statuses(), requests())


def key_for(msg: Message) -> str:
    if isinstance(msg, PoseMsg):
        return KEYS.pose(msg.robot)
    if isinstance(msg, TileMsg):
        return KEYS.tile(msg.robot, msg.tx, msg.ty)
    if isinstance(msg, RangesMsg):
        return KEYS.ranges(msg.robot)
    if isinstance(msg, StatusMsg):
        return KEYS.status(msg.robot)
    return KEYS.map_query(msg.robot)


def a_pose(**changes: object) -> dict[str, object]:
    fields: dict[str, object] = {
        "v": SCHEMA_VERSION,
        "robot": 3,
        "t": 12.5,
        "seq": 9,
        "x": 1.0,
        "y": -2.0,
        "theta": 0.5,
        "cov": COV,
        "source": "fix",
        "n_anchors": 3,
    }
    fields.update(changes)
    return fields


def a_tile(**changes: object) -> dict[str, object]:
    log_odds = np.zeros((64, 64))
    log_odds[20:40, 30] = 3.5
    fields: dict[str, object] = {
        "v": SCHEMA_VERSION,
        "robot": 3,
        "t": 1.0,
        "tx": -2,
        "ty": 5,
        "version": 4,
        "resolution_m": 0.05,
        "tile_cells": 64,
        "data": encode_tile(log_odds),
    }
    fields.update(changes)
    return fields


def reason_of(key: str, payload: bytes) -> DropReason:
    with pytest.raises(InvalidMessage) as info:
        decode(key, payload, KEYS)
    assert isinstance(info.value, WireError)
    return info.value.reason


def pack(obj: object) -> bytes:
    out: bytes = msgpack.packb(obj, use_bin_type=True)
    return out


# ------------------------------------------------------------------------------ keys


def test_key_layout() -> None:
    assert KEYS.pose(3) == "team/lava/robot/3/pose"
    assert KEYS.tile(3, -1, 20) == "team/lava/robot/3/map/-1_20"
    assert KEYS.ranges(0) == "team/lava/robot/0/ranges"
    assert KEYS.status(7) == "team/lava/robot/7/status"
    assert KEYS.alive(7) == "team/lava/robot/7/alive"
    assert KEYS.map_query(7) == "team/lava/robot/7/map/**"
    assert KEYS.all_poses() == "team/lava/robot/*/pose"
    assert KEYS.all_tiles() == "team/lava/robot/*/map/*"
    assert KEYS.all_alive() == "team/lava/robot/*/alive"
    assert KEYS.all_maps() == "team/lava/robot/*/map/**"
    assert KEYS.everything() == "team/lava/**"
    assert KEYS.sink_status() == "team/lava/sink/status"
    assert KEYS.robot_of(KEYS.tile(12, 3, 4)) == 12
    assert KEYS.robot_of(KEYS.alive(0)) == 0
    with pytest.raises(WireError):
        KEYS.robot_of(KEYS.sink_status())


@given(robot_ids, tile_indices, tile_indices)
def test_keys_parse_round_trip(robot: int, tx: int, ty: int) -> None:
    assert KEYS.parse(KEYS.pose(robot)) == ParsedKey(KeyKind.POSE, robot, None)
    assert KEYS.parse(KEYS.tile(robot, tx, ty)) == ParsedKey(KeyKind.TILE, robot, (tx, ty))
    assert KEYS.parse(KEYS.ranges(robot)).kind is KeyKind.RANGES
    assert KEYS.parse(KEYS.status(robot)).kind is KeyKind.STATUS
    assert KEYS.parse(KEYS.alive(robot)).kind is KeyKind.ALIVE
    assert KEYS.parse(KEYS.map_query(robot)) == ParsedKey(KeyKind.MAP_QUERY, robot, None)
    assert parse_tile_id(tile_id(tx, ty)) == (tx, ty)


@pytest.mark.parametrize(
    "key",
    [
        "team/other/robot/3/pose",
        "team/lava/robot/03/pose",
        "team/lava/robot/-3/pose",
        "team/lava/robot/65536/pose",
        "team/lava/robot/x/pose",
        "team/lava/robot/3/posee",
        "team/lava/robot/3",
        "team/lava/robot/3/map/1-2",
        "team/lava/robot/3/map/01_2",
        "team/lava/robot/3/map/-0_2",
        "team/lava/robot/3/map/1_2/extra",
        f"team/lava/robot/3/map/{MAX_TILE_INDEX + 1}_0",
        "team/lava/robots/3/pose",
        "",
    ],
)
def test_foreign_keys_are_unknown(key: str) -> None:
    with pytest.raises(InvalidMessage) as info:
        KEYS.parse(key)
    assert info.value.reason is DropReason.UNKNOWN_KEY


@pytest.mark.parametrize("team", ["", "a/b", "a*", "$x", "a b", "-lead", "x" * 65, "é"])
def test_team_names_must_be_one_safe_chunk(team: str) -> None:
    with pytest.raises(WireError, match="team name"):
        Keys(team)


def test_robot_ids_out_of_range_are_refused() -> None:
    with pytest.raises(WireError, match="outside"):
        KEYS.pose(MAX_ROBOT_ID + 1)
    with pytest.raises(WireError, match="must be an int"):
        KEYS.pose(True)


# ------------------------------------------------------------------------------ round trips


@given(messages)
def test_every_message_round_trips(msg: Message) -> None:
    payload = encode(msg)
    assert len(payload) <= MAX_PAYLOAD
    assert decode(key_for(msg), payload, KEYS) == msg


def test_pose_payload_is_compact() -> None:
    payload = encode(PoseMsg.model_validate(a_pose()))
    assert len(payload) < 200  # 10 Hz * 200 B = 2 kB/s per robot


def test_pose_property_is_the_team_frame_triple() -> None:
    assert PoseMsg.model_validate(a_pose()).pose == (1.0, -2.0, 0.5)


def test_a_grid_tile_crosses_the_wire_intact() -> None:
    rng = np.random.default_rng(1)
    log_odds = rng.integers(-127, 128, size=(64, 64)) / 16.0  # noise on the grid's lattice
    data = encode_tile(log_odds)
    assert 4096 < len(data) <= MAX_TILE_BYTES
    msg = TileMsg.model_validate(a_tile(data=data))
    out = decode(KEYS.tile(3, -2, 5), encode(msg), KEYS)
    assert isinstance(out, TileMsg)
    np.testing.assert_allclose(decode_tile(out.data, 64), decode_tile(data, 64))
    np.testing.assert_array_equal(decode_tile(out.data, 64), log_odds)


def test_tile_request_wants_only_newer_tiles() -> None:
    req = TileRequest(robot=2, have={"0_0": 3, "-1_4": 0})
    assert not req.wants(0, 0, 3)
    assert req.wants(0, 0, 4)
    assert not req.wants(-1, 4, 0)
    assert req.wants(9, 9, 0)


# ------------------------------------------------------------------------------ bad input


def test_malformed_msgpack() -> None:
    assert reason_of(KEYS.pose(3), b"\xc1") is DropReason.MSGPACK
    assert reason_of(KEYS.pose(3), pack(a_pose())[:-3]) is DropReason.MSGPACK
    assert reason_of(KEYS.pose(3), pack(a_pose()) + b"\x00") is DropReason.MSGPACK
    assert reason_of(KEYS.pose(3), b"") is DropReason.MSGPACK
    assert reason_of(KEYS.pose(3), pack({1: 2})) is DropReason.MSGPACK  # non-string map key


@pytest.mark.parametrize(
    ("fields", "reason"),
    [
        ([1, 2, 3], DropReason.SCHEMA),
        ("pose", DropReason.SCHEMA),
        ({k: v for k, v in a_pose().items() if k != "v"}, DropReason.VERSION),
        (a_pose(v=2), DropReason.VERSION),
        (a_pose(v=0), DropReason.VERSION),
        (a_pose(v="1"), DropReason.VERSION),
        (a_pose(v=True), DropReason.VERSION),
        (a_pose(v=1.0), DropReason.VERSION),
        (a_pose(x=math.nan), DropReason.NAN),
        (a_pose(y=math.inf), DropReason.NAN),
        (a_pose(cov=(*COV[:8], -math.inf)), DropReason.NAN),
        (a_pose(seq=math.nan), DropReason.NAN),  # NaN even where an int belongs
        (a_pose(extra=1), DropReason.SCHEMA),
        ({k: v for k, v in a_pose().items() if k != "seq"}, DropReason.SCHEMA),
        (a_pose(robot="3"), DropReason.SCHEMA),
        (a_pose(robot=True), DropReason.SCHEMA),
        (a_pose(seq=-1), DropReason.SCHEMA),
        (a_pose(x="1.0"), DropReason.SCHEMA),
        (a_pose(source="guess"), DropReason.SCHEMA),
        (a_pose(cov=COV[:8]), DropReason.SCHEMA),
        (a_pose(cov=(-1.0, *COV[1:])), DropReason.SCHEMA),
        (a_pose(cov=(0.01, 0.5, 0.0, 0.0, 0.02, 0.0, 0.0, 0.0, 0.003)), DropReason.SCHEMA),
        (a_pose(robot=4), DropReason.KEY_MISMATCH),
    ],
)
def test_bad_pose_is_dropped_with_its_reason(fields: object, reason: DropReason) -> None:
    assert reason_of(KEYS.pose(3), pack(fields)) is reason


def test_bad_tiles_are_dropped_with_their_reason() -> None:
    key = KEYS.tile(3, -2, 5)
    assert decode(key, pack(a_tile()), KEYS) == TileMsg.model_validate(a_tile())
    assert reason_of(key, pack(a_tile(data=b"x" * (MAX_TILE_BYTES + 1)))) is DropReason.OVERSIZE
    assert reason_of(key, pack(a_tile(tile_cells=129))) is DropReason.SCHEMA
    assert reason_of(key, pack(a_tile(resolution_m=0.0))) is DropReason.SCHEMA
    assert reason_of(key, pack(a_tile(data="text"))) is DropReason.SCHEMA
    assert reason_of(key, pack(a_tile(tx=-1))) is DropReason.KEY_MISMATCH
    assert reason_of(key, pack(a_tile(ty=6))) is DropReason.KEY_MISMATCH
    assert reason_of(KEYS.tile(4, -2, 5), pack(a_tile())) is DropReason.KEY_MISMATCH


def test_oversized_payload_is_dropped_unread() -> None:
    assert reason_of(KEYS.status(3), b"\x00" * (MAX_PAYLOAD + 1)) is DropReason.OVERSIZE


def test_bad_ranges_are_schema_errors() -> None:
    good = RangesMsg(
        robot=1,
        t=0.0,
        window=4,
        anchors=[
            RangeObs(peer=0, mean_m=1.5, spread_m=0.02, n=10),
            RangeObs(peer=2, mean_m=2.5, spread_m=0.03, n=10),
        ],
        x=0.0,
        y=0.0,
        theta=0.0,
        cov=COV,
        odom_increment=(0.4, 0.0, 0.1),
        odom_cov=COV,
        odom_from_window=0,
    )
    key = KEYS.ranges(1)
    assert decode(key, encode(good), KEYS) == good
    assert good.pose == (0.0, 0.0, 0.0)
    fields = good.model_dump()
    obs = fields["anchors"][0]
    for change in [
        {"anchors": (obs, obs)},
        {"anchors": ({**obs, "peer": 1},)},
        {"anchors": ({**obs, "mean_m": -1.5},)},
        {"anchors": ({**obs, "n": 0},)},
        {"anchors": ({**obs, "extra": 0},)},
        {"anchors": ((0, 1.5, 0.02, 10),)},
        {"odom_from_window": 4},
        {"odom_cov": None},
        {"window": -1},
    ]:
        assert reason_of(key, pack({**fields, **change})) is DropReason.SCHEMA, change


def test_bad_tile_request() -> None:
    key = KEYS.map_query(2)
    assert reason_of(key, pack({"v": 1, "robot": 2, "have": {"0-0": 1}})) is DropReason.SCHEMA
    assert reason_of(key, pack({"v": 1, "robot": 2, "have": {"0_0": -1}})) is DropReason.SCHEMA
    assert reason_of(key, pack({"v": 1, "robot": 5, "have": {}})) is DropReason.KEY_MISMATCH


def test_liveliness_keys_carry_no_message() -> None:
    assert reason_of(KEYS.alive(3), pack(a_pose())) is DropReason.UNKNOWN_KEY
    assert reason_of("team/other/robot/3/pose", pack(a_pose())) is DropReason.UNKNOWN_KEY


def test_encode_refuses_a_message_larger_than_the_payload_limit() -> None:
    have = {tile_id(-MAX_TILE_INDEX + i, -MAX_TILE_INDEX): 2**32 for i in range(16384)}
    with pytest.raises(WireError, match="encodes to"):
        encode(TileRequest(robot=1, have=have))


@given(st.binary(max_size=600))
def test_random_bytes_raise_only_wire_errors(payload: bytes) -> None:
    for key in (KEYS.pose(3), KEYS.tile(3, -2, 5), KEYS.ranges(3), KEYS.status(3)):
        with contextlib.suppress(InvalidMessage):
            assert decode(key, payload, KEYS).robot == 3


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(
            st.sampled_from([*a_pose().keys(), "data", "have", "zz"]), inner, max_size=6
        )
    ),
    max_leaves=20,
)


@given(msgpack_values)
def test_random_msgpack_values_raise_only_wire_errors(value: object) -> None:
    payload = pack(value)
    for key in (KEYS.pose(3), KEYS.tile(3, -2, 5), KEYS.map_query(3), KEYS.status(3)):
        with contextlib.suppress(InvalidMessage):
            assert decode(key, payload, KEYS).robot == 3


@given(st.data())
def test_corrupted_valid_payloads_raise_only_wire_errors(data: st.DataObject) -> None:
    msg = data.draw(messages)
    payload = bytearray(encode(msg))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(payload) - 1))
        payload[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(payload)))
    try:
        out = decode(key_for(msg), bytes(payload[:cut]), KEYS)
    except InvalidMessage:
        return
    assert type(out) is type(msg)  # a benign corruption still decodes to a valid message
    assert out.robot == msg.robot


def test_drop_counter_counts_per_reason() -> None:
    drops = DropCounter()
    assert try_decode(KEYS.pose(3), b"\xc1", KEYS, drops) is None
    assert try_decode(KEYS.pose(3), b"\xc1", KEYS, drops) is None
    assert try_decode(KEYS.pose(3), pack(a_pose(robot=4)), KEYS, drops) is None
    assert try_decode(KEYS.pose(3), pack(a_pose()), KEYS, drops) == PoseMsg.model_validate(a_pose())
    assert drops[DropReason.MSGPACK] == 2
    assert drops[DropReason.KEY_MISMATCH] == 1
    assert drops[DropReason.NAN] == 0
    assert drops.total == 3
    assert drops.as_dict() == {"key_mismatch": 1, "msgpack": 2}
    assert "robot 4" in drops.last[DropReason.KEY_MISMATCH]
    drops.count(WireError("tile_cells 32 differs from the sink's"))
    drops.count(WireError("undecodable tile"), DropReason.TILE_DATA)
    assert drops.as_dict() == {"key_mismatch": 1, "msgpack": 2, "other": 1, "tile_data": 1}


def test_models_refuse_bad_values_at_construction() -> None:
    with pytest.raises(ValueError, match="finite"):
        PoseMsg.model_validate(a_pose(x=math.nan))
    lax = PoseMsg.model_validate(a_pose(cov=list(COV), x=np.float64(1.0)))  # Python side: lax
    assert lax.cov == COV
    assert lax == PoseMsg.model_validate(a_pose())
    msg = PoseMsg.model_validate(a_pose())
    with pytest.raises(ValueError, match="frozen"):
        msg.x = 2.0  # type: ignore[misc]


def _team_state(n: int = 4, robot: int = 2) -> dict[str, object]:
    dim = 5 * n
    cov = np.eye(dim) * 1e-4
    return {
        "v": SCHEMA_VERSION,
        "robot": robot,
        "t": 12.5,
        "ids": list(range(n)),
        "mean": [0.1 * i for i in range(dim)],
        "cov": cov.astype("<f8").tobytes(),
    }


def test_team_state_round_trips_exactly() -> None:
    fields = _team_state()
    msg = decode(KEYS.team_state(2), msgpack.packb(fields), KEYS)
    assert isinstance(msg, TeamStateMsg)
    assert KEYS.parse(KEYS.team_state(2)).kind is KeyKind.TEAM_STATE
    cov = np.frombuffer(msg.cov, dtype="<f8").reshape(20, 20)
    assert np.array_equal(cov, np.eye(20) * 1e-4)
    again = decode(KEYS.team_state(2), encode(msg), KEYS)
    assert again == msg
    # 16 robots: 80 states, a 51 kB covariance, well under the payload limit
    assert len(encode(TeamStateMsg.model_validate(_team_state(16)))) < 60_000


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"ids": [0, 1, 3, 2]}, DropReason.SCHEMA),  # not sorted
        ({"ids": [0, 1, 2, 2]}, DropReason.SCHEMA),  # repeated
        ({"mean": [0.0] * 19}, DropReason.SCHEMA),  # 4 robots need 20
        ({"cov": b"\x00" * 100}, DropReason.SCHEMA),  # not 20 x 20 float64
        ({"ids": [0, 1, 3, 4]}, DropReason.SCHEMA),  # the sender is not in it
        ({"mean": [math.nan] * 20}, DropReason.NAN),
        ({"ids": list(range(33))}, DropReason.SCHEMA),  # beyond MAX_TEAM_STATE_ROBOTS
    ],
)
def test_bad_team_states_are_dropped_with_their_reason(
    change: dict[str, object], reason: DropReason
) -> None:
    fields = {**_team_state(), **change}
    assert reason_of(KEYS.team_state(2), msgpack.packb(fields)) is reason


# ------------------------------------------------------------------------------ odometry


def _odom(n: int = 4) -> dict[str, object]:
    return {
        "v": SCHEMA_VERSION,
        "robot": 2,
        "stamps": [10.0 + 0.05 * k for k in range(n)],
        "poses": [[0.01 * k, 0.0, 0.001 * k] for k in range(n)],
    }


@given(
    st.lists(
        st.tuples(st.floats(0.001, 1.0), finite, finite, st.floats(-math.pi, math.pi)),
        min_size=1,
        max_size=64,
    )
)
def test_odometry_batches_round_trip(readings: list[tuple[float, float, float, float]]) -> None:
    t, stamps = 0.0, []
    for dt, *_ in readings:
        t += dt
        stamps.append(t)
    poses = tuple((x, y, th) for _, x, y, th in readings)
    msg = OdomMsg(robot=5, stamps=tuple(stamps), poses=poses)
    assert KEYS.odom(5) == "team/lava/robot/5/odom"
    assert KEYS.parse(KEYS.odom(5)).kind is KeyKind.ODOM
    assert decode(KEYS.odom(5), encode(msg), KEYS) == msg


def test_an_odometry_batch_is_small() -> None:
    # 4 readings (5 Hz at the base's 20 Hz): ~0.9 kB/s per robot
    assert len(encode(OdomMsg.model_validate(_odom(4)))) < 180


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"stamps": [10.0, 10.1, 10.1, 10.2]}, DropReason.SCHEMA),  # not increasing
        ({"stamps": [10.0, 10.1]}, DropReason.SCHEMA),  # fewer stamps than poses
        ({"stamps": [], "poses": []}, DropReason.SCHEMA),  # empty
        ({"poses": [[0.0, 0.0]] * 4}, DropReason.SCHEMA),  # not (x, y, theta)
        ({"poses": [[math.nan, 0.0, 0.0]] * 4}, DropReason.NAN),
        ({"stamps": [float(k) for k in range(65)], "poses": [[0.0] * 3] * 65}, DropReason.SCHEMA),
        ({"robot": 3}, DropReason.KEY_MISMATCH),  # on robot 2's key
    ],
)
def test_bad_odometry_batches_are_dropped_with_their_reason(
    change: dict[str, object], reason: DropReason
) -> None:
    fields = {**_odom(), **change}
    assert reason_of(KEYS.odom(2), msgpack.packb(fields)) is reason


def test_a_range_carries_its_sampling_midpoint() -> None:
    obs = RangeObs(peer=1, mean_m=2.0, spread_m=0.1, n=10, t_mid=12.25)
    msg = RangesMsg(robot=0, t=12.5, window=3, anchors=(obs,), x=0.0, y=0.0, theta=0.0)
    back = decode(KEYS.ranges(0), encode(msg), KEYS)
    assert isinstance(back, RangesMsg)
    assert back.anchors[0].t_mid == 12.25
    old = {**msg.model_dump(), "anchors": [{"peer": 1, "mean_m": 2.0, "spread_m": 0.1, "n": 10}]}
    back = decode(KEYS.ranges(0), msgpack.packb(old), KEYS)  # a sender without it
    assert isinstance(back, RangesMsg)
    assert back.anchors[0].t_mid is None
