"""Compiled kernels for the per-message hot paths, with the pure code as the fallback.

``teamd._fastcore`` is a small C extension that setuptools builds at install time when a C
compiler is present (``setup.py``; optional, so installing never fails for want of one). It
holds exact twins of

* the 2-D ``wls`` trilateration of :func:`teamd.localize.trilaterate` (linear seed, weighted
  Gauss–Newton, mirror twins of flat anchor sets, F⁻¹ covariance; baselines spec §6.2), and
* the beam tracing of :func:`teamd.grid.trace_scan` (the cells each beam crosses, Amanatides
  & Woo 1987, occupied endpoints written last), and
* one range round of the joint team filter, :meth:`teamd.teamfilter.TeamFilter.update_ranges`
  with the optimal gain (linearise, gate, iterated update, P − K (P Hᵀ)ᵀ).

"Exact" means bit-identical results: the C code evaluates the same IEEE double expressions
in the same order, without fused multiply-adds, and calls the same ``pow``/``math.hypot``/
``math.fsum`` the Python code calls. The team round is the exception: numpy runs its products
in BLAS and its solve in LAPACK, in summation orders of their own, so the kernel agrees to
rounding (~1e-15 relative), not to the bit. Every kernel returns ``None`` when the extension
is not loaded, and :func:`wls2` and :func:`team_range_update` also when they decline an input
(anything the Python path would reject or handles in a branch kept only there); the caller
then runs the Python path.

:data:`AVAILABLE` says whether the extension loaded. ``TEAMD_FASTCORE=0`` in the environment
turns it off for the process (to time or check the Python path).

Pure numerics: nothing here imports asyncio, Zenoh or a driver.
"""

from __future__ import annotations

import importlib
import logging
import os
from typing import NamedTuple, Protocol, cast

import numpy as np
import numpy.typing as npt

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
CodeArray = npt.NDArray[np.uint8]

__all__ = [
    "AVAILABLE",
    "MAX_ANCHORS",
    "TeamRound",
    "Wls2Fix",
    "team_range_update",
    "trace_cells",
    "wls2",
]

_RawWls2 = tuple[float, float, int, bool, bool, tuple[float, float] | None, int]


class _Kernels(Protocol):
    MAX_ANCHORS: int

    def wls2(
        self,
        anchors: object,
        ranges: object,
        sigmas: object,
        prior: object,
        position: FloatArray,
        covariance: FloatArray,
        /,
    ) -> _RawWls2 | None: ...

    def trace_cells(
        self, u0: float, v0: float, du: object, dv: object, hit: object, /
    ) -> tuple[int, int, int, int, bytearray]: ...

    def team_range_update(
        self,
        x: FloatArray,
        P: FloatArray,
        base: int,
        peer_bases: list[int],
        ranges: object,
        sigmas: object,
        offsets: object,
        gate_chi2: float,
        x_out: FloatArray,
        P_out: FloatArray,
        /,
    ) -> tuple[int, int, int, bool] | None: ...


def _load() -> _Kernels | None:
    if os.environ.get("TEAMD_FASTCORE", "1").strip().lower() in {"0", "false", "no", "off"}:
        log.info("teamd._fastcore disabled by TEAMD_FASTCORE; using the Python paths")
        return None
    try:
        return cast(_Kernels, importlib.import_module("teamd._fastcore"))
    except ImportError as exc:
        log.info("teamd._fastcore not built (%s); using the Python paths", exc)
        return None


_ext = _load()

AVAILABLE: bool = _ext is not None
"""Whether the compiled kernels are in use (tests may set it False to force the fallback)."""

_empty = np.empty

MAX_ANCHORS: int = 64 if _ext is None else _ext.MAX_ANCHORS
"""More anchors than this are left to the Python path."""


class Wls2Fix(NamedTuple):
    """One 2-D WLS fix, the fields of :class:`teamd.localize.Fix` the kernel computes.

    ``position`` (2,) m; ``covariance`` (2, 2) m², F⁻¹ at the solution (plus the twin spread
    when ``ambiguous``); ``residual_rms_m`` over all ``n_anchors``; ``chi2`` Σ wᵢ eᵢ²;
    ``iterations`` Gauss–Newton steps of the chosen solution; ``twin`` (2,) the mirror
    solution of a flat anchor set when it could not be ruled out, else None.
    """

    position: FloatArray
    covariance: FloatArray
    residual_rms_m: float
    chi2: float
    iterations: int
    degenerate: bool
    ambiguous: bool
    twin: FloatArray | None
    n_anchors: int


def wls2(
    anchors_xy: object,
    ranges_m: object,
    sigmas_m: object = None,
    prior_xy: object = None,
) -> Wls2Fix | None:
    """2-D ``trilaterate(anchors_xy, ranges_m, sigmas_m, "wls", prior_xy)`` in C, or None.

    ``anchors_xy`` (k, 2) m, ``ranges_m`` (k,) m, ``sigmas_m`` None, a scalar or (k,) m,
    ``prior_xy`` None or (≥ 2,) m: float64 buffers (numpy arrays, any strides) or lists and
    tuples of numbers. None means "run the Python path": the extension is missing, or the
    input is something the Python path rejects (it raises :class:`GeometryError` naming the
    problem), another dtype, 3-D, more than :data:`MAX_ANCHORS` anchors, fewer than three
    distinct anchor positions, a Fisher information too weak for the closed-form inverse
    (the Python path floors its eigenvalues and flags the fix degenerate), or a non-finite
    solution.
    """
    if not AVAILABLE or _ext is None:
        return None
    # the kernel fills fresh arrays: cheaper than building them from Python floats
    position, covariance = _empty(2), _empty((2, 2))
    raw = _ext.wls2(anchors_xy, ranges_m, sigmas_m, prior_xy, position, covariance)
    if raw is None:
        return None
    rms, chi2, iterations, degenerate, ambiguous, twin, k = raw
    return Wls2Fix(
        position,
        covariance,
        rms,
        chi2,
        iterations,
        degenerate,
        ambiguous,
        None if twin is None else np.array(twin),
        k,
    )


def trace_cells(
    u0: float,
    v0: float,
    du_cells: FloatArray,
    dv_cells: FloatArray,
    hit: npt.NDArray[np.bool_],
) -> tuple[int, int, CodeArray] | None:
    """The cells a scan's beams mark, as :func:`teamd.grid.trace_scan` computes them, or None
    when the extension is not loaded.

    Beams start at ``(u0, v0)`` in cell units within the start cell (0, 0) and end at
    ``(u0 + du_cells, v0 + dv_cells)``, (n,) float64 each; ``hit`` (n,) bool marks beams whose
    endpoint is an obstacle. Returns ``(cmin, rmin, codes)``: ``codes`` (h, w) uint8, element
    ``[r, c]`` is cell ``(cmin + c, rmin + r)`` relative to the start cell, 0 untouched,
    1 free (crossed), 2 occupied (a hit endpoint; overrides any crossing).

    Raises ValueError for non-finite or mismatched inputs, TypeError for another dtype, and
    IndexError where a beam so short that its slope overflows the cell lattice would land
    outside the window (the numpy path raises IndexError there too).
    """
    if not AVAILABLE or _ext is None:
        return None
    cmin, rmin, height, width, buf = _ext.trace_cells(u0, v0, du_cells, dv_cells, hit)
    codes: CodeArray = np.frombuffer(buf, dtype=np.uint8).reshape(height, width)
    return cmin, rmin, codes


class TeamRound(NamedTuple):
    """What one range round of the team filter did: ranges ``used``, ``gated`` (innovation
    above the gate) and ``dropped`` (unknown peer, non-finite or negative value); ``x`` (n,)
    and ``P`` (n, n) the new mean and covariance, None when the state stays as it was."""

    used: int
    gated: int
    dropped: int
    x: FloatArray | None
    P: FloatArray | None


def team_range_update(
    x: FloatArray,
    P: FloatArray,
    base: int,
    peer_bases: list[int],
    ranges_m: object,
    sigmas_m: object,
    offsets_xy: object,
    gate_chi2: float,
) -> TeamRound | None:
    """One ``TeamFilter.update_ranges`` round (optimal gain) in C, or None.

    ``x`` (n,) and ``P`` (n, n) C-contiguous float64, the joint mean and covariance (read,
    never written); ``base`` the mover's first state; ``peer_bases`` one entry per range, the
    peer's first state or -1 for a peer to drop (unknown, or the mover itself); ``ranges_m``,
    ``sigmas_m`` (k,) m and ``offsets_xy`` None or (k, 2) m as float64 buffers or lists.
    None means "run the Python path": the extension is missing, a shape, dtype or index is
    not what the filter holds (the Python path raises naming it), more than
    :data:`MAX_ANCHORS` ranges, or an innovation covariance that is not positive definite.
    """
    if not AVAILABLE or _ext is None:
        return None
    n = x.shape[0]
    x_out, P_out = _empty(n), _empty((n, n))
    raw = _ext.team_range_update(
        x, P, base, peer_bases, ranges_m, sigmas_m, offsets_xy, gate_chi2, x_out, P_out
    )
    if raw is None:
        return None
    used, gated, dropped, updated = raw
    if not updated:
        return TeamRound(used, gated, dropped, None, None)
    return TeamRound(used, gated, dropped, x_out, P_out)
