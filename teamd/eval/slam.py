"""The SLAM baseline: MRPT's ``rbpf-slam`` (Debian ``mrpt-apps``) on a robot's CARMEN log.

Pipeline per robot (specs/baselines.md §2):

1. :func:`teamd.sim.export.write_carmen` writes the robot's odometry and scans (FLASER lines);
2. ``carmen2rawlog`` turns them into an observation-only rawlog;
3. ``mrpt_sf`` (``mrpt_sf.cpp`` here, built once by :func:`build_converter` against Debian's
   ``libmrpt-obs-dev``) makes the Actions/SensoryFrame rawlog that ``rbpf-slam`` requires
   (with an observation-only rawlog it segfaults);
4. ``rbpf-slam`` runs headless with the config :func:`write_config` writes;
5. :func:`read_result` reads ``log_times.txt`` (per-step exec ms, inserted flag),
   ``log_estimated_path.txt`` (mean pose per step, in the frame of the first pose, i.e. the
   robot's start pose) and the final grid map PNG with its ``_limits.txt``.

Rawlog step k is scan k of the robot's log, so the SLAM path lines up with the log's scan
times and true poses. Nothing here needs MRPT to import; :func:`mrpt_missing` says what is
absent.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from teamd.errors import TeamdError
from teamd.png import read_png

__all__ = [
    "MrptError",
    "MrptUnavailable",
    "SlamResult",
    "SlamSettings",
    "build_converter",
    "mrpt_missing",
    "read_result",
    "run_rbpf_slam",
    "write_config",
]

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

CONVERTER_SOURCE = Path(__file__).with_name("mrpt_sf.cpp")
MAP_PNG = "finalMap_mrpt__maps__COccupancyGridMap2D_00.png"
MAP_LIMITS = "finalMap_mrpt__maps__COccupancyGridMap2D_00_limits.txt"
_TOOLS = ("rbpf-slam", "carmen2rawlog", "g++")
_MRPT_INCLUDE = Path("/usr/include/mrpt")
_MRPT_LIBS = (
    "mrpt-obs",
    "mrpt-io",
    "mrpt-serialization",
    "mrpt-poses",
    "mrpt-math",
    "mrpt-system",
    "mrpt-rtti",
    "mrpt-core",
)
INSTALL_HINT = "apt-get install mrpt-apps libmrpt-obs-dev g++"


class MrptError(TeamdError, RuntimeError):
    """An MRPT tool failed or wrote output that cannot be read; the message names which."""


class MrptUnavailable(MrptError):
    """The MRPT tools or headers are not installed (the message says what is missing)."""


class SlamSettings(BaseModel):
    """rbpf-slam configuration (the ``[MappingApplication]`` keys of MRPT 2.5.8's ini files).

    Defaults: ``PF_algorithm = 2`` (pfOptimalProposal, the scan-matching approximation of the
    optimal proposal on the grid map: Grisetti's method), fixed sample size, multinomial
    resampling at ESS < 0.5·N; a 0.05 m grid like teamd's; the likelihood-field sensor model of
    the shipped ``gridmapping_optimal_sampling.ini`` with its range cut to the LiDAR's 3.5 m.
    Scans are processed the way GMapping does, only after the robot moved: the PF runs and a
    scan is inserted every 1.0 m or 0.5 rad (28.65°) of odometry (``localizeLinDistance`` /
    ``insertionLinDistance``), GMapping's own defaults (``linearUpdate`` / ``angularUpdate``
    of the ROS node the paper's baseline ran; MRPT's shipped ``gridmapping_optimal_sampling.ini``
    uses 1.0 m / 40°). A standing robot's scans, 3/4 of a TDMA mission, cost rbpf-slam a few
    µs each and change nothing.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    particles: int = Field(50, ge=1, le=10_000)
    pf_algorithm: Literal[0, 1, 2, 3] = 2
    resampling: Literal[0, 1, 2, 3] = 0
    ess_threshold: float = Field(0.5, gt=0, le=1)
    resolution_m: float = Field(0.05, gt=0)
    localize_lin_m: float = Field(1.0, ge=0)
    localize_ang_deg: float = Field(28.65, ge=0)
    insert_lin_m: float = Field(1.0, ge=0)
    insert_ang_deg: float = Field(28.65, ge=0)
    max_range_m: float = Field(3.5, gt=0)
    lf_std_hit_m: float = Field(0.20, gt=0)
    lf_decimation: int = Field(5, ge=1)
    max_occupancy_certainty: float = Field(0.6, gt=0.5, lt=1)
    # powFactor: the exponent on each particle's observation likelihood (MRPT's shipped
    # value 0.01 flattens the weights of 72 decimated beams into near-uniform ones).
    pow_factor: float = Field(0.01, gt=0, le=1)
    pf_aux_max_samples: int = Field(400, ge=1)  # pfAuxFilterOptimal_MaximumSearchSamples
    # The odometry motion model (CActionRobotMovement2D's Gaussian model, MRPT's field units):
    # σ_xy = a1·d + a2·|Δθ| (a2 in m/rad), σ_θ = a3·d + a4·|Δθ| (a3 in rad/m), with floors.
    # None: MRPT's defaults (1 %, 0.057 m/rad, 1°/m, 5 %, 0.01 m, 0.2°).
    motion_model: tuple[float, float, float, float, float, float] | None = None
    # ICP of PF_algorithm 2 (CICP::TConfigParams): the initial and final correspondence
    # distances; MRPT's defaults 0.75 m / 0.1 m.
    icp_threshold_m: float = Field(0.75, gt=0)
    icp_smallest_threshold_m: float = Field(0.1, gt=0)
    seed: int = Field(0, ge=0)  # RANDOM_SEED: rbpf-slam otherwise seeds from the clock
    log_frequency: int = Field(0, ge=0)  # >0 also saves mapping_%05u.png every that many steps
    timeout_s: float = Field(3600.0, gt=0)


@dataclass
class SlamResult:
    """One robot's rbpf-slam run. Arrays are per rawlog step (= per scan of the log)."""

    robot_id: int
    particles: int
    out_dir: Path
    path_local: FloatArray  # (s, 3) mean pose, start-pose frame
    step_ms: FloatArray  # (s,) rbpf-slam's own exec time per step
    inserted: npt.NDArray[np.bool_]  # (s,) a frame was inserted into the map at this step
    map_gray: npt.NDArray[np.uint8]  # (H, W), row 0 = max y; 255 free, 0 occupied
    map_limits_m: tuple[float, float, float, float]  # x_min, x_max, y_min, y_max (local)
    wall_s: float

    @property
    def n_steps(self) -> int:
        return int(self.step_ms.shape[0])


def mrpt_missing() -> str | None:
    """None if the tools and headers the baseline needs are present, else what is missing."""
    absent = [t for t in _TOOLS if shutil.which(t) is None]
    if not (_MRPT_INCLUDE / "obs" / "include" / "mrpt" / "obs" / "CRawlog.h").is_file():
        absent.append("libmrpt-obs-dev headers")
    if not absent:
        return None
    return f"MRPT baseline unavailable: missing {', '.join(absent)} (install: {INSTALL_HINT})"


def _require_mrpt() -> None:
    reason = mrpt_missing()
    if reason is not None:
        raise MrptUnavailable(reason)


def build_converter(cache_dir: Path | str) -> Path:
    """Compile ``mrpt_sf.cpp`` into ``cache_dir`` (once per source version); returns the binary.

    Debian ships MRPT's CMake configs but no pkg-config files, so the include directories are
    the per-module ``/usr/include/mrpt/<module>/include`` trees.
    """
    _require_mrpt()
    src = CONVERTER_SOURCE.read_bytes()
    digest = hashlib.sha256(src).hexdigest()[:12]
    out_dir = Path(cache_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    binary = out_dir / f"mrpt_sf-{digest}"
    if binary.is_file() and os.access(binary, os.X_OK):
        return binary
    includes = [f"-I{d}" for d in sorted(_MRPT_INCLUDE.glob("*/include"))]
    tmp = binary.with_name(f"{binary.name}.{os.getpid()}.tmp")  # two builders may race
    cmd = [
        "g++",
        "-O1",
        "-std=c++17",
        str(CONVERTER_SOURCE),
        "-o",
        str(tmp),
        *includes,
        f"-I{_MRPT_INCLUDE}",
        *(f"-l{lib}" for lib in _MRPT_LIBS),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise MrptError(f"building mrpt_sf failed (rc {proc.returncode}): {proc.stderr[-2000:]}")
    os.replace(tmp, binary)
    log.info("built %s", binary)
    return binary


def write_config(path: Path, rawlog: Path, out_dir: Path, s: SlamSettings) -> Path:
    """Write the rbpf-slam ini for ``rawlog`` with outputs in ``out_dir``; returns ``path``."""
    text = f"""# rbpf-slam config written by teamd.eval.slam (MRPT 2.5.8 keys)
[MappingApplication]
rawlog_file={rawlog}
rawlog_offset=0
logOutput_dir={out_dir}
LOG_FREQUENCY={s.log_frequency if s.log_frequency > 0 else 1_000_000_000}
GENERATE_LOG_JOINT_H=0
GENERATE_LOG_INFO=0
SAVE_MAP_IMAGES=1
SAVE_3D_SCENE=0
SAVE_POSE_LOG=0
SAVE_ENOSE_READINGS=0
CAMERA_3DSCENE_FOLLOWS_ROBOT=0
SHOW_PROGRESS_IN_WINDOW=0
insertionLinDistance={s.insert_lin_m}
insertionAngDistance_deg={s.insert_ang_deg}
localizeLinDistance={s.localize_lin_m}
localizeAngDistance_deg={s.localize_ang_deg}
verbosity_level=WARN
RANDOM_SEED={s.seed}
PF_algorithm={s.pf_algorithm}
adaptiveSampleSize=0
resamplingMethod={s.resampling}
sampleSize={s.particles}
BETA={s.ess_threshold}
occupancyGrid_count=1
gasGrid_count=0
landmarksMap_count=0
beaconMap_count=0
pointsMap_count=0
likelihoodMapSelection=-1
powFactor={s.pow_factor}
pfAuxFilterOptimal_MaximumSearchSamples={s.pf_aux_max_samples}
pfOptimalProposal_mapSelection=0
thresholdDist={s.icp_threshold_m}
smallestThresholdDist={s.icp_smallest_threshold_m}

[MappingApplication_occupancyGrid_00_creationOpts]
resolution={s.resolution_m}
disableSaveAs3DObject=1

[MappingApplication_occupancyGrid_00_insertOpts]
mapAltitude=0
useMapAltitude=0
maxDistanceInsertion={s.max_range_m}
maxOccupancyUpdateCertainty={s.max_occupancy_certainty}
considerInvalidRangesAsFreeSpace=1
minLaserScanNoiseStd=0.001
wideningBeamsWithDistance=0

[MappingApplication_occupancyGrid_00_likelihoodOpts]
likelihoodMethod=4
LF_decimation={s.lf_decimation}
LF_stdHit={s.lf_std_hit_m}
LF_maxCorrsDistance=0.30
LF_zHit=0.999
LF_zRandom=0.001
LF_maxRange={s.max_range_m}
LF_alternateAverageMethod=0
enableLikelihoodCache=1
"""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _run(cmd: list[str], what: str, timeout_s: float, cwd: Path | None = None) -> str:
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=timeout_s, check=False, cwd=cwd
        )
    except subprocess.TimeoutExpired as exc:
        raise MrptError(f"{what} timed out after {timeout_s:.0f} s") from exc
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout)[-1500:]
        raise MrptError(f"{what} failed (rc {proc.returncode}): {tail}")
    return proc.stdout


def run_rbpf_slam(
    carmen_log: Path,
    work_dir: Path,
    settings: SlamSettings,
    converter: Path,
    *,
    robot_id: int,
) -> SlamResult:
    """Convert ``carmen_log`` and run rbpf-slam on it in ``work_dir`` (created, reused)."""
    _require_mrpt()
    # rbpf-slam runs in work_dir: every path it is given must be absolute.
    work_dir = work_dir.resolve()
    carmen_log, converter = carmen_log.resolve(), converter.resolve()
    work_dir.mkdir(parents=True, exist_ok=True)
    obs_rawlog = work_dir / "obs.rawlog"
    sf_rawlog = work_dir / "sf.rawlog"
    out_dir = work_dir / "rbpf"
    t0 = time.monotonic()
    _run(
        ["carmen2rawlog", "-i", str(carmen_log), "-o", str(obs_rawlog), "-w", "-q"],
        f"carmen2rawlog on {carmen_log}",
        settings.timeout_s,
    )
    motion = [f"{v:.9g}" for v in settings.motion_model] if settings.motion_model else []
    said = _run(
        [str(converter), str(obs_rawlog), str(sf_rawlog), *motion], "mrpt_sf", settings.timeout_s
    )
    log.debug("robot %d: %s", robot_id, said.strip())
    ini = write_config(work_dir / "rbpf-slam.ini", sf_rawlog, out_dir, settings)
    # rbpf-slam wipes logOutput_dir itself; run in work_dir so stray files land there.
    _run(["rbpf-slam", str(ini)], f"rbpf-slam on {sf_rawlog}", settings.timeout_s, cwd=work_dir)
    wall_s = time.monotonic() - t0
    return read_result(out_dir, robot_id=robot_id, particles=settings.particles, wall_s=wall_s)


def _numeric_rows(path: Path, min_cols: int) -> FloatArray:
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise MrptError(f"{path}: cannot read rbpf-slam output: {exc}") from exc
    rows: list[list[float]] = []
    for lineno, line in enumerate(lines, 1):
        text = line.strip()
        if not text or text.startswith(("%", "#")):
            continue
        try:
            values = [float(v) for v in text.split()]
        except ValueError as exc:
            raise MrptError(f"{path}:{lineno}: not numeric: {text[:80]!r}") from exc
        if len(values) < min_cols or not all(math.isfinite(v) for v in values):
            raise MrptError(f"{path}:{lineno}: expected {min_cols} finite numbers: {text[:80]!r}")
        rows.append(values[:min_cols])
    if not rows:
        raise MrptError(f"{path}: no data rows")
    return np.asarray(rows, dtype=np.float64)


def parse_times(path: Path) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """``log_times.txt``: (exec ms (s,), inserted (s,)) indexed by step."""
    rows = _numeric_rows(path, 4)
    steps = rows[:, 0].astype(np.int64)
    if np.any(steps != np.arange(steps.shape[0])):
        raise MrptError(f"{path}: steps are not 0, 1, 2, ...")
    return rows[:, 1], rows[:, 3] > 0.5


def parse_path(path: Path, n_steps: int) -> FloatArray:
    """``log_estimated_path.txt`` (step x y z yaw pitch roll t): (n_steps, 3) x, y, yaw.

    Steps missing from the file (none in MRPT 2.5.8, but tolerated) hold the previous pose.
    """
    rows = _numeric_rows(path, 5)
    steps = rows[:, 0].astype(np.int64)
    if steps.min() < 0 or steps.max() >= n_steps:
        raise MrptError(f"{path}: step {int(steps.max())} outside 0..{n_steps - 1}")
    out = np.zeros((n_steps, 3))
    have = np.zeros(n_steps, dtype=np.bool_)
    out[steps] = rows[:, [1, 2, 4]]
    have[steps] = True
    for k in range(1, n_steps):
        if not have[k]:
            out[k] = out[k - 1]
    return out


def parse_limits(path: Path) -> tuple[float, float, float, float]:
    rows = _numeric_rows(path, 4)
    x0, x1, y0, y1 = (float(v) for v in rows[0])
    if not (x1 > x0 and y1 > y0):
        raise MrptError(f"{path}: empty map limits {rows[0].tolist()}")
    return x0, x1, y0, y1


def read_result(out_dir: Path, *, robot_id: int, particles: int, wall_s: float) -> SlamResult:
    """Read an rbpf-slam output directory (see the module docstring)."""
    step_ms, inserted = parse_times(out_dir / "log_times.txt")
    path = parse_path(out_dir / "log_estimated_path.txt", step_ms.shape[0])
    try:
        gray = read_png(out_dir / MAP_PNG)
    except (OSError, ValueError) as exc:
        raise MrptError(f"{out_dir / MAP_PNG}: cannot read the final map: {exc}") from exc
    if gray.ndim == 3:
        gray = gray[..., 0]
    return SlamResult(
        robot_id=robot_id,
        particles=particles,
        out_dir=out_dir,
        path_local=path,
        step_ms=step_ms,
        inserted=inserted,
        map_gray=np.ascontiguousarray(gray),
        map_limits_m=parse_limits(out_dir / MAP_LIMITS),
        wall_s=wall_s,
    )
