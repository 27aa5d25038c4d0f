"""The wire: every key expression and message schema of a TEAM mesh, in one place.

Pure module (msgpack + pydantic); it imports nothing from Zenoh or asyncio, so anybody can talk to a
team from their own code with just these schemas. ``teamd.mesh`` moves the bytes.

Key space, for a team named ``<team>`` and an integer robot id ``<id>`` (decimal, no leading
zeros)::

    team/<team>/robot/<id>/pose          PoseMsg, 10 Hz (paper Table II: position publish rate)
    team/<team>/robot/<id>/map/<tx>_<ty> TileMsg, changed tiles at 1 Hz (paper Table II: map rate)
    team/<team>/robot/<id>/ranges        RangesMsg, one per TDMA window (pose-graph input)
    team/<team>/robot/<id>/teamstate     TeamStateMsg, the joint team filter after the sender's
                                         window (estimator "team"), for the next mover
    team/<team>/robot/<id>/odom          OdomMsg, raw wheel odometry in batches (estimator
                                         "team" in concurrent mode: every robot's replica)
    team/<team>/robot/<id>/status        StatusMsg, health and counters
    team/<team>/robot/<id>/alive         liveliness token (no payload): the robot is in the team
    team/<team>/robot/<id>/map/**        queryable; the query payload is a TileRequest and the
                                         replies are TileMsg on the tile keys above
    team/<team>/sink/status              the sink's status (JSON, informational)

Payloads are msgpack maps whose field names are the model fields below; every map carries
``v`` (the schema version, :data:`SCHEMA_VERSION`) and ``robot`` (which must equal the key's id).
Delivery is at-least-once (see ``teamd.mesh``): a receiver must treat a repeated message as
harmless, which poses (``seq``) and tiles (``version``) make easy.
"""

from __future__ import annotations

import enum
import logging
import math
import re
from collections import Counter
from typing import Annotated, Final, Literal, NamedTuple

import msgpack
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    ValidationError,
    field_validator,
    model_validator,
)

from teamd.errors import WireError

log = logging.getLogger(__name__)

SCHEMA_VERSION: Final = 1
"""Bumped on any change a version-1 reader would misread; readers drop other versions."""

MAX_PAYLOAD: Final = 256 * 1024
"""Largest payload decoded at all (a TileRequest for ~16k tiles fits); larger is dropped unread."""

MAX_TILE_CELLS: Final = 128
"""Largest tile edge in cells."""

MAX_TILE_BYTES: Final = 8 * 1024
"""Largest encoded tile. ``teamd.grid.encode_tile`` of a 64x64 tile is a 6-byte header plus
zlib of 4096 int8 cells: at most 4116 B even for noise (zlib's compressBound), so an honest
64-cell tile always fits. A larger ``data`` is dropped as "oversize" before anyone inflates it."""

MAX_ROBOT_ID: Final = 65535
MAX_TEAM_STATE_ROBOTS: Final = 32
"""Largest team in a TeamStateMsg: 160 states, a 205 kB covariance (under MAX_PAYLOAD)."""
TEAM_STATE_DIM: Final = 5
MAX_ANCHORS: Final = 64
MAX_ODOM_BATCH: Final = 64
"""Most odometry readings in one OdomMsg (3 s at the TurtleBot3's 20 Hz)."""
MAX_TILE_INDEX: Final = 1 << 20
MAX_DICT_ENTRIES: Final = 64
MAX_HAVE_ENTRIES: Final = 16384

_TEAM_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
_INT_RE = re.compile(r"-?(0|[1-9][0-9]*)")
_ID_RE = re.compile(r"0|[1-9][0-9]*")
_STATE_RE = r"^[a-z][a-z0-9_]{0,31}$"
_NAME_RE = r"^[A-Za-z0-9_.:-]{1,64}$"


class DropReason(enum.StrEnum):
    """Why an incoming message was dropped; the names are the keys of status counters."""

    OVERSIZE = "oversize"  # payload > MAX_PAYLOAD, tile data > MAX_TILE_BYTES or inflates past
    MSGPACK = "msgpack"  # not decodable msgpack
    SCHEMA = "schema"  # not a map, missing/extra/ill-typed field, value out of range
    VERSION = "version"  # missing or different schema version
    NAN = "nan"  # NaN or inf anywhere in the message
    KEY_MISMATCH = "key_mismatch"  # robot id or tile indices disagree with the key
    UNKNOWN_KEY = "unknown_key"  # the key is not one of ours, or carries no message
    TILE_DATA = "tile_data"  # tile bytes the grid cannot decode (counted by the receiver)
    OTHER = "other"  # a plain WireError raised by a consumer


class InvalidMessage(WireError):
    """A message that must be dropped; ``reason`` says which counter it goes to."""

    def __init__(self, reason: DropReason, detail: str, *, key: str = "") -> None:
        self.reason = reason
        self.detail = detail
        self.key = key
        where = f" on {key!r}" if key else ""
        super().__init__(f"{reason.value}{where}: {detail}")


# --------------------------------------------------------------------------------------------
# key expressions


class KeyKind(enum.StrEnum):
    POSE = "pose"
    TILE = "tile"
    RANGES = "ranges"
    STATUS = "status"
    ALIVE = "alive"
    MAP_QUERY = "map_query"
    TEAM_STATE = "teamstate"
    ODOM = "odom"


class ParsedKey(NamedTuple):
    kind: KeyKind
    robot: int
    tile: tuple[int, int] | None  # (tx, ty) for TILE keys


_LEAF_KINDS: Final = {
    "pose": KeyKind.POSE,
    "ranges": KeyKind.RANGES,
    "status": KeyKind.STATUS,
    "alive": KeyKind.ALIVE,
    "teamstate": KeyKind.TEAM_STATE,
    "odom": KeyKind.ODOM,
}


def tile_id(tx: int, ty: int) -> str:
    """The ``<tx>_<ty>`` chunk naming a tile, as in keys and in ``TileRequest.have``."""
    return f"{tx}_{ty}"


def parse_tile_id(chunk: str) -> tuple[int, int]:
    """Inverse of :func:`tile_id`; only the canonical spelling is accepted (one key per tile)."""
    tx_s, sep, ty_s = chunk.partition("_")
    if not sep or not _INT_RE.fullmatch(tx_s) or not _INT_RE.fullmatch(ty_s):
        raise ValueError(f"tile id {chunk!r} is not <tx>_<ty> with canonical integers")
    tx, ty = int(tx_s), int(ty_s)
    if chunk != tile_id(tx, ty):  # rejects "-0"
        raise ValueError(f"tile id {chunk!r} is not canonical")
    if abs(tx) > MAX_TILE_INDEX or abs(ty) > MAX_TILE_INDEX:
        raise ValueError(f"tile id {chunk!r} is beyond ±{MAX_TILE_INDEX}")
    return tx, ty


def _check_robot_id(robot_id: int) -> int:
    if isinstance(robot_id, bool) or not isinstance(robot_id, int):
        raise WireError(f"robot id must be an int, got {robot_id!r}")
    if not 0 <= robot_id <= MAX_ROBOT_ID:
        raise WireError(f"robot id {robot_id} outside 0..{MAX_ROBOT_ID}")
    return robot_id


class Keys:
    """Every key expression of one team.

    >>> Keys("lava").tile(3, -1, 2)
    'team/lava/robot/3/map/-1_2'
    """

    def __init__(self, team: str) -> None:
        if not _TEAM_RE.fullmatch(team):
            raise WireError(
                f"team name {team!r} must be 1-64 chars of A-Z a-z 0-9 _ - (starting with a"
                " letter or digit) so it is one literal key-expression chunk"
            )
        self.team = team
        self.prefix = f"team/{team}"

    def __repr__(self) -> str:
        return f"Keys({self.team!r})"

    def robot(self, robot_id: int) -> str:
        return f"{self.prefix}/robot/{_check_robot_id(robot_id)}"

    def pose(self, robot_id: int) -> str:
        return f"{self.robot(robot_id)}/pose"

    def tile(self, robot_id: int, tx: int, ty: int) -> str:
        if abs(tx) > MAX_TILE_INDEX or abs(ty) > MAX_TILE_INDEX:
            raise WireError(f"tile index ({tx}, {ty}) beyond ±{MAX_TILE_INDEX}")
        return f"{self.robot(robot_id)}/map/{tile_id(tx, ty)}"

    def ranges(self, robot_id: int) -> str:
        return f"{self.robot(robot_id)}/ranges"

    def status(self, robot_id: int) -> str:
        return f"{self.robot(robot_id)}/status"

    def alive(self, robot_id: int) -> str:
        """The robot's liveliness token."""
        return f"{self.robot(robot_id)}/alive"

    def map_query(self, robot_id: int) -> str:
        """The robot's map queryable, and the selector a sink queries it with."""
        return f"{self.robot(robot_id)}/map/**"

    def sink_status(self) -> str:
        return f"{self.prefix}/sink/status"

    def robot_tiles(self, robot_id: int) -> str:
        return f"{self.robot(robot_id)}/map/*"

    def all_poses(self) -> str:
        return f"{self.prefix}/robot/*/pose"

    def all_tiles(self) -> str:
        return f"{self.prefix}/robot/*/map/*"

    def all_ranges(self) -> str:
        return f"{self.prefix}/robot/*/ranges"

    def team_state(self, robot_id: int) -> str:
        return f"{self.robot(robot_id)}/teamstate"

    def all_team_states(self) -> str:
        return f"{self.prefix}/robot/*/teamstate"

    def odom(self, robot_id: int) -> str:
        return f"{self.robot(robot_id)}/odom"

    def all_odom(self) -> str:
        return f"{self.prefix}/robot/*/odom"

    def all_status(self) -> str:
        return f"{self.prefix}/robot/*/status"

    def all_alive(self) -> str:
        return f"{self.prefix}/robot/*/alive"

    def all_maps(self) -> str:
        """Selector that queries every robot's map queryable at once."""
        return f"{self.prefix}/robot/*/map/**"

    def everything(self) -> str:
        return f"{self.prefix}/**"

    def robot_of(self, key: str) -> int:
        """The robot id in any robot key (pose, tile, alive, ...); InvalidMessage otherwise."""
        return self.parse(key).robot

    def parse(self, key: str) -> ParsedKey:
        """Split a concrete key (or a map-query selector) into kind, robot id and tile indices."""
        parts = key.split("/")
        if len(parts) < 5 or parts[0] != "team" or parts[1] != self.team or parts[2] != "robot":
            raise InvalidMessage(DropReason.UNKNOWN_KEY, f"not under {self.prefix}/robot/", key=key)
        id_s = parts[3]
        if not _ID_RE.fullmatch(id_s) or int(id_s) > MAX_ROBOT_ID:
            raise InvalidMessage(DropReason.UNKNOWN_KEY, f"bad robot id {id_s!r}", key=key)
        robot_id = int(id_s)
        rest = parts[4:]
        if len(rest) == 1 and rest[0] in _LEAF_KINDS:
            return ParsedKey(_LEAF_KINDS[rest[0]], robot_id, None)
        if len(rest) == 2 and rest[0] == "map":
            if rest[1] == "**":
                return ParsedKey(KeyKind.MAP_QUERY, robot_id, None)
            try:
                return ParsedKey(KeyKind.TILE, robot_id, parse_tile_id(rest[1]))
            except ValueError as exc:
                raise InvalidMessage(DropReason.UNKNOWN_KEY, str(exc), key=key) from exc
        raise InvalidMessage(DropReason.UNKNOWN_KEY, f"unknown kind {'/'.join(rest)!r}", key=key)


# --------------------------------------------------------------------------------------------
# schemas

RobotId = Annotated[int, Field(ge=0, le=MAX_ROBOT_ID)]
Count = Annotated[int, Field(ge=0)]
TileIndex = Annotated[int, Field(ge=-MAX_TILE_INDEX, le=MAX_TILE_INDEX)]
Pose3 = tuple[float, float, float]
"""(x_m, y_m, theta_rad) in the team frame (robot 0 at the origin, paper §III-A)."""
Cov9 = tuple[float, float, float, float, float, float, float, float, float]
"""Row-major 3x3 covariance of (x_m, y_m, theta_rad): m², m·rad, rad²."""
ShortName = Annotated[str, StringConstraints(pattern=_NAME_RE)]


def _check_cov(cov: Cov9, name: str) -> Cov9:
    scale = 1.0 + max(abs(c) for c in cov)
    for i in range(3):
        if cov[4 * i] < 0.0:
            raise ValueError(f"{name} diagonal {i} is negative ({cov[4 * i]})")
        for j in range(i + 1, 3):
            if abs(cov[3 * i + j] - cov[3 * j + i]) > 1e-9 * scale:
                raise ValueError(f"{name} is not symmetric at ({i}, {j})")
    return cov


_MODEL_CONFIG: Final = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class _Wire(BaseModel):
    # decode() validates strictly (a wire int is never a string or a bool); constructing from
    # Python is lax so lists and numpy floats work. allow_inf_nan: no NaN ever enters a daemon.
    model_config = _MODEL_CONFIG

    v: Literal[1] = SCHEMA_VERSION
    robot: RobotId


class PoseMsg(_Wire):
    """The moving or standing robot's pose estimate in the team frame."""

    t: float  # s, the sender's team clock
    seq: Count  # per-robot counter: duplicates and reordering are detectable
    x: float  # m
    y: float  # m
    theta: float  # rad, counter-clockwise from the team x axis
    cov: Cov9
    source: Literal["fix", "odometry", "init"]  # trilateration fix, dead reckoning, or §III-A init
    n_anchors: Annotated[int, Field(ge=0, le=MAX_ANCHORS)]
    moving: bool = False  # in its TDMA window: not usable as an anchor (paper §III-B)
    # The team frame from pairwise ranges (paper §III-A) is fixed only up to a reflection; a robot
    # that has resolved it by motion publishes in the reflected (x -> -x) frame and sets this.
    mirrored: bool = False

    @field_validator("cov")
    @classmethod
    def _cov_ok(cls, cov: Cov9) -> Cov9:
        return _check_cov(cov, "cov")

    @property
    def pose(self) -> Pose3:
        return (self.x, self.y, self.theta)


class TileMsg(_Wire):
    """One occupancy-grid tile of a robot's own map; ``version`` grows each time it changes.

    Tile (tx, ty) of edge N cells at ``resolution_m`` covers x in [tx·N·r, (tx+1)·N·r) and y in
    [ty·N·r, (ty+1)·N·r) of the team frame. ``data`` is ``teamd.grid.encode_tile`` output: the
    header ``b"TG"``, format version, step exponent k, tile_cells (big-endian ``>2sBBH``), then
    zlib of N·N int8 log-odds in steps of 2**-k, row-major with rows along +y. The wire checks
    only its size; the grid's decoder checks the content (bounded inflate).
    """

    t: float  # s, when this version was made
    tx: TileIndex
    ty: TileIndex
    version: Count
    resolution_m: Annotated[float, Field(gt=0.0, le=10.0)]
    tile_cells: Annotated[int, Field(ge=1, le=MAX_TILE_CELLS)]
    data: Annotated[bytes, Field(max_length=MAX_TILE_BYTES)]


class RangeObs(BaseModel):
    """One averaged UWB two-way range to a standing robot (paper: UWBRange, 10 samples)."""

    model_config = _MODEL_CONFIG

    peer: RobotId
    mean_m: Annotated[float, Field(ge=0.0)]
    spread_m: Annotated[float, Field(ge=0.0)]
    n: Annotated[int, Field(ge=1)]
    # s, team clock: the mean instant of the samples (a moving pair's range holds there)
    t_mid: float | None = None


class RangesMsg(_Wire):
    """What a robot measured at a stop in its TDMA window: input for a team pose-graph smoother.

    ``anchors`` are the ranges; (x, y, theta) the pose estimate at the stop (team frame) and
    ``cov`` its covariance. ``odom_increment`` = (dx_m, dy_m, dtheta_rad) is the wheel-odometry
    motion from the stop of window ``odom_from_window`` to this stop, expressed in the frame of
    that earlier stop (an SE(2) relative-pose edge), ``odom_cov`` its covariance; all three are
    None when there is no earlier stop.
    """

    t: float
    window: Count  # TDMA window index of this stop
    anchors: Annotated[tuple[RangeObs, ...], Field(max_length=MAX_ANCHORS)]
    x: float
    y: float
    theta: float
    cov: Cov9 | None = None
    odom_increment: Pose3 | None = None
    odom_cov: Cov9 | None = None
    odom_from_window: Count | None = None

    @field_validator("cov", "odom_cov")
    @classmethod
    def _cov_ok(cls, cov: Cov9 | None) -> Cov9 | None:
        return None if cov is None else _check_cov(cov, "covariance")

    @model_validator(mode="after")
    def _consistent(self) -> RangesMsg:
        peers = [a.peer for a in self.anchors]
        if len(set(peers)) != len(peers):
            raise ValueError("an anchor appears twice")
        if self.robot in peers:
            raise ValueError("a robot cannot range to itself")
        odom = (self.odom_increment, self.odom_cov, self.odom_from_window)
        if any(o is None for o in odom) and any(o is not None for o in odom):
            raise ValueError("odom_increment, odom_cov and odom_from_window go together")
        if self.odom_from_window is not None and self.odom_from_window >= self.window:
            raise ValueError("odom_from_window must precede window")
        return self

    @property
    def pose(self) -> Pose3:
        return (self.x, self.y, self.theta)


class StatusMsg(_Wire):
    """Health of one robot, published at a low rate for operators and the sink."""

    t: float
    state: Annotated[str, StringConstraints(pattern=_STATE_RE)]
    window: Count | None = None
    battery_v: Annotated[float, Field(ge=0.0)] | None = None
    battery_pct: Annotated[float, Field(ge=0.0, le=100.0)] | None = None
    anchors: Annotated[tuple[RobotId, ...], Field(max_length=MAX_ANCHORS)] = ()
    drops: Annotated[dict[ShortName, Count], Field(max_length=MAX_DICT_ENTRIES)] = Field(
        default_factory=dict
    )
    counters: Annotated[dict[ShortName, Count], Field(max_length=MAX_DICT_ENTRIES)] = Field(
        default_factory=dict
    )


class TileRequest(_Wire):
    """The sink's map-query payload: send me every tile newer than the version I hold.

    ``robot`` is the robot being asked; ``have`` maps ``"<tx>_<ty>"`` to the version held.
    A query without payload means "everything".
    """

    have: Annotated[dict[str, Count], Field(max_length=MAX_HAVE_ENTRIES)] = Field(
        default_factory=dict
    )

    @field_validator("have")
    @classmethod
    def _tile_ids_ok(cls, have: dict[str, int]) -> dict[str, int]:
        for chunk in have:
            parse_tile_id(chunk)
        return have

    def wants(self, tx: int, ty: int, version: int) -> bool:
        held = self.have.get(tile_id(tx, ty))
        return held is None or version > held


class TeamStateMsg(_Wire):
    """The joint team filter (``teamd.teamfilter``) as the sender left it at the end of its
    TDMA window: robot ``ids`` (sorted), the mean (5 per robot: x_m, y_m, theta_rad, gyro bias
    rad/s, wheel scale error) and the full covariance as little-endian float64, row-major."""

    t: float  # s, team clock: the newest state wins
    ids: Annotated[tuple[RobotId, ...], Field(min_length=1, max_length=MAX_TEAM_STATE_ROBOTS)]
    mean: Annotated[tuple[float, ...], Field(max_length=TEAM_STATE_DIM * MAX_TEAM_STATE_ROBOTS)]
    cov: Annotated[bytes, Field(max_length=8 * (TEAM_STATE_DIM * MAX_TEAM_STATE_ROBOTS) ** 2)]

    @model_validator(mode="after")
    def _shapes(self) -> TeamStateMsg:
        n = TEAM_STATE_DIM * len(self.ids)
        if list(self.ids) != sorted(set(self.ids)):
            raise ValueError("ids must be sorted and unique")
        if self.robot not in self.ids:
            raise ValueError("the sender must be in ids")
        if len(self.mean) != n or len(self.cov) != 8 * n * n:
            raise ValueError(f"{len(self.ids)} robots need {n} means and {n}x{n} covariances")
        return self


class OdomMsg(_Wire):
    """A batch of the sender's raw wheel odometry: ``poses`` (x_m, y_m, theta_rad in its own
    odometry frame, as the base reports them) at ``stamps`` (s, team clock, increasing). Every
    robot's replica of the concurrent-mode team filter (``teamd.replica``) predicts the sender
    with these."""

    stamps: Annotated[tuple[float, ...], Field(min_length=1, max_length=MAX_ODOM_BATCH)]
    poses: Annotated[tuple[Pose3, ...], Field(min_length=1, max_length=MAX_ODOM_BATCH)]

    @model_validator(mode="after")
    def _shapes(self) -> OdomMsg:
        if len(self.stamps) != len(self.poses):
            raise ValueError(f"{len(self.stamps)} stamps for {len(self.poses)} poses")
        if any(b <= a for a, b in zip(self.stamps, self.stamps[1:], strict=False)):
            raise ValueError("stamps must increase")
        return self


Message = PoseMsg | TileMsg | RangesMsg | StatusMsg | TileRequest | TeamStateMsg | OdomMsg

_MessageModel = (
    type[PoseMsg]
    | type[TileMsg]
    | type[RangesMsg]
    | type[StatusMsg]
    | type[TileRequest]
    | type[TeamStateMsg]
    | type[OdomMsg]
)
_MODEL_OF_KIND: Final[dict[KeyKind, _MessageModel]] = {
    KeyKind.POSE: PoseMsg,
    KeyKind.TILE: TileMsg,
    KeyKind.RANGES: RangesMsg,
    KeyKind.STATUS: StatusMsg,
    KeyKind.MAP_QUERY: TileRequest,
    KeyKind.TEAM_STATE: TeamStateMsg,
    KeyKind.ODOM: OdomMsg,
}


# --------------------------------------------------------------------------------------------
# encode / decode


def encode(msg: Message) -> bytes:
    """Serialise a message to its msgpack payload."""
    payload: bytes = msgpack.packb(msg.model_dump(), use_bin_type=True)
    if len(payload) > MAX_PAYLOAD:
        raise WireError(f"{type(msg).__name__} encodes to {len(payload)} B > {MAX_PAYLOAD}")
    return payload


def _has_non_finite(obj: object) -> bool:
    # iterative: a hostile payload may nest deeply
    stack = [obj]
    while stack:
        item = stack.pop()
        if isinstance(item, float):
            if not math.isfinite(item):
                return True
        elif isinstance(item, tuple | list):
            stack.extend(item)
        elif isinstance(item, dict):
            stack.extend(item.values())
    return False


def decode(key: str, payload: bytes, keys: Keys) -> Message:
    """Parse and validate the payload that arrived on ``key``.

    Raises :class:`InvalidMessage` (a :class:`~teamd.errors.WireError`) whose ``reason`` names the
    problem; nothing else escapes, whatever the bytes.
    """
    parsed = keys.parse(key)
    model = _MODEL_OF_KIND.get(parsed.kind)
    if model is None:
        raise InvalidMessage(DropReason.UNKNOWN_KEY, "liveliness keys carry no message", key=key)
    if len(payload) > MAX_PAYLOAD:
        raise InvalidMessage(DropReason.OVERSIZE, f"{len(payload)} B > {MAX_PAYLOAD}", key=key)
    try:
        obj = msgpack.unpackb(payload, raw=False, use_list=False, strict_map_key=True)
    except Exception as exc:  # the C unpacker raises several unrelated types; all mean malformed
        raise InvalidMessage(DropReason.MSGPACK, f"{type(exc).__name__}: {exc}", key=key) from exc
    if not isinstance(obj, dict):
        raise InvalidMessage(DropReason.SCHEMA, f"not a map but {type(obj).__name__}", key=key)
    version = obj.get("v")
    if version is None:
        raise InvalidMessage(DropReason.VERSION, "no schema version 'v'", key=key)
    if type(version) is not int or version != SCHEMA_VERSION:
        raise InvalidMessage(
            DropReason.VERSION, f"schema version {version!r}, expected {SCHEMA_VERSION}", key=key
        )
    try:
        # allow_inf_nan=False: a message that validates holds no NaN or inf anywhere, so the
        # walk over every value is only needed to name why one failed (NaN where an int
        # belongs fails as a type error); it cost a quarter of a decode
        msg: Message = model.model_validate(obj, strict=True)
    except ValidationError as exc:
        if _has_non_finite(obj):
            raise InvalidMessage(DropReason.NAN, "NaN or inf in the message", key=key) from None
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "message"
        detail = f"{model.__name__}.{where}: {first['msg']}"
        if first["type"] == "bytes_too_long":
            raise InvalidMessage(DropReason.OVERSIZE, detail, key=key) from exc
        raise InvalidMessage(DropReason.SCHEMA, detail, key=key) from exc
    if msg.robot != parsed.robot:
        raise InvalidMessage(
            DropReason.KEY_MISMATCH, f"robot {msg.robot} on robot {parsed.robot}'s key", key=key
        )
    if isinstance(msg, TileMsg) and (msg.tx, msg.ty) != parsed.tile:
        raise InvalidMessage(
            DropReason.KEY_MISMATCH, f"tile ({msg.tx}, {msg.ty}) on key tile {parsed.tile}", key=key
        )
    return msg


class DropCounter:
    """Counts dropped messages per :class:`DropReason`, for the daemons' status.

    The first drop of each reason is logged at WARNING, later ones at DEBUG, so a flood of
    garbage cannot flood the journal.
    """

    def __init__(self) -> None:
        self._counts: Counter[DropReason] = Counter()
        self.last: dict[DropReason, str] = {}

    def count(self, err: WireError, reason: DropReason | None = None) -> None:
        """Count one drop: ``err.reason`` for an InvalidMessage, else ``reason`` or OTHER."""
        if reason is None:
            reason = err.reason if isinstance(err, InvalidMessage) else DropReason.OTHER
        first = reason not in self._counts
        self._counts[reason] += 1
        self.last[reason] = str(err)
        if first:
            log.warning("dropping message: %s", err)
        else:
            log.debug("dropping message: %s", err)

    def __getitem__(self, reason: DropReason) -> int:
        return self._counts[reason]

    @property
    def total(self) -> int:
        return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        return {reason.value: n for reason, n in sorted(self._counts.items())}


def try_decode(key: str, payload: bytes, keys: Keys, drops: DropCounter) -> Message | None:
    """:func:`decode`, counting the drop and returning None instead of raising."""
    try:
        return decode(key, payload, keys)
    except InvalidMessage as err:
        drops.count(err)
        return None
