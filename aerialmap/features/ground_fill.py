"""Gap fills of the ground filter's rasters: harmonic relaxation and the thin-plate (biharmonic) fill.

:func:`fill_gaps` gives every unknown cell the value of the nearest known cell, then relaxes the unknown
cells towards the harmonic interpolant (Jacobi sweeps of the 4-neighbour mean). :func:`fill_gaps_biharmonic`
refills the unknown cells near known ones with the discrete thin-plate surface through the known cells,
each gap one banded Cholesky solve (large gaps in windows of the global lattice). :class:`_FillCache` runs
both for the refinement passes of :mod:`aerialmap.features.ground`, keeping what depends only on a mask
that did not change (plans, the blocks' Cholesky factors). The compiled kernels are in
:mod:`aerialmap.features._fill_kernels`. A cell's fill depends only on its gap and the cells around it,
bit for bit, whatever the number of numba threads, so tiles agree with the whole-survey run.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from ..errors import InputError
from ._fill_kernels import jacobi_relax, thin_plate_blocks, thin_plate_blocks_stored, thin_plate_layout


def fill_gaps(values: np.ndarray, known: np.ndarray, *, iterations: int = 30) -> np.ndarray:
    """Fill the unknown cells of a raster: nearest known cell, then harmonic relaxation.

    Known cells keep their value. Each unknown cell first takes the value of the nearest known cell
    (Euclidean, scipy's distance transform), then ``iterations`` Jacobi sweeps of the 4-neighbour average
    (known cells fixed; mirror boundary) smooth the fill towards the harmonic interpolant. Small gaps
    converge to it; large gaps keep a smoothed nearest-neighbour shape. Local and translation invariant.

    Parameters
    ----------
    values : (rows, cols) array
        Raster; values at unknown cells are ignored.
    known : (rows, cols) bool
        Cells whose value is known.
    iterations : int
        Relaxation sweeps.

    Returns
    -------
    (rows, cols) float64
    """
    values = np.asarray(values, dtype=np.float64)
    return _fill_apply(values, _fill_plan(np.asarray(known, dtype=bool)), iterations)


def _fill_plan(known: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """What :func:`fill_gaps` needs of the mask: nearest known cell of every cell, the unknown cells."""
    if known.all():
        return None
    if not known.any():
        raise InputError("cannot fill a raster with no known cell; the ground filter found no ground")
    from scipy import ndimage  # imported where used: off classify's start-up

    ri, ci = ndimage.distance_transform_edt(~known, return_distances=False, return_indices=True)
    return ri, ci, np.ascontiguousarray(np.argwhere(~known), dtype=np.int64)


def _fill_apply(values: np.ndarray, plan, iterations: int) -> np.ndarray:
    if plan is None:
        return values.copy()
    ri, ci, unknown_rc = plan
    out = values[ri, ci]
    if iterations > 0:
        jacobi_relax(out, unknown_rc, int(iterations))
    return out


BIHARMONIC_BLOCK_CELLS = 4096  # gaps up to this many cells (and 64 cells across) are solved whole
BIHARMONIC_BLOCK_SPAN = 64
BIHARMONIC_WINDOW = 24  # larger gaps are solved in windows of the global lattice, this many cells wide


def fill_gaps_biharmonic(filled: np.ndarray, known: np.ndarray, *, reach: int,
                         origin: tuple[int, int] = (0, 0), shift: int = 0) -> np.ndarray:
    """Refill the unknown cells near known ones with the biharmonic (thin-plate) interpolant.

    The unknown cells within ``reach`` cells (chessboard distance) of a known cell take the values that
    minimise the sum of the squared 5-point Laplacians of the raster (edge replication): a discrete
    thin-plate surface through the known cells. Unlike the harmonic fill it continues the slopes on either
    side of a gap, so a ridge that the openings cut off is filled as a ridge, not as a flat valley; on a
    plane both are exact. Cells further than ``reach`` from known ones keep their value in ``filled``.

    Each gap (the cells to solve for, grouped when within 2 cells of each other) is one sparse system,
    solved exactly by a banded Cholesky factorisation along its shorter side. A gap larger than
    ``BIHARMONIC_BLOCK_CELLS`` cells or ``BIHARMONIC_BLOCK_SPAN`` cells across (sparse data, where almost
    every cell is a gap) is solved in square windows of ``BIHARMONIC_WINDOW`` cells on the global lattice,
    offset by ``shift`` cells, each with the cells outside it held fixed. Either way a cell's value depends
    only on its gap and the cells around it, bit for bit, so tiles agree with the whole-survey run, and
    translating the raster by whole cells changes nothing in gaps solved whole.

    Parameters
    ----------
    filled : (rows, cols) float64
        Raster with every cell filled (e.g. by :func:`fill_gaps`); known cells are kept.
    known : (rows, cols) bool
        Cells whose value is data.
    reach : int
        Unknown cells up to this many cells from a known cell are solved for; 0 returns ``filled``.
    origin : (int, int)
        Global lattice ``(row0, col0)`` of the raster (rows count down from ``row0``, as in :class:`Grid`).
    shift : int
        Offset of the windows of large gaps, in cells.

    Returns
    -------
    (rows, cols) float64
    """
    out = np.array(filled, dtype=np.float64)
    plan = _biharmonic_plan(np.asarray(known, dtype=bool), reach, origin, shift)
    if plan is not None:
        thin_plate_blocks(out, plan.cells, plan.block_ptr, numba.get_num_threads())
    return out


class _ThinPlatePlan(NamedTuple):
    """What :func:`fill_gaps_biharmonic` solves for: ``cells`` in elimination order, block ``b`` being
    ``cells[block_ptr[b]:block_ptr[b + 1]]``; ``whole`` (rows, cols): the cells of gaps solved whole,
    whose input values nothing reads; ``windowed``: some gap is solved in windows (the plan then depends
    on the shift)."""

    cells: np.ndarray
    block_ptr: np.ndarray
    whole: np.ndarray
    windowed: bool


def _biharmonic_plan(known: np.ndarray, reach: int, origin: tuple[int, int], shift: int) -> _ThinPlatePlan | None:
    """The cells :func:`fill_gaps_biharmonic` solves for, in elimination order, and where blocks start."""
    from scipy import ndimage

    unknown = ~known
    if reach <= 0 or not unknown.any() or unknown.all():
        return None
    band = unknown & (ndimage.distance_transform_cdt(unknown, metric="chessboard") <= reach)
    square = np.ones((3, 3), dtype=bool)
    labels, _ = ndimage.label(ndimage.binary_dilation(band, structure=square), structure=square)
    cells = np.flatnonzero(band)
    lab = labels.ravel()[cells]
    r, c = np.divmod(cells, known.shape[1])
    spans = ndimage.find_objects(labels)
    height = np.array([0] + [s[0].stop - s[0].start for s in spans])
    width = np.array([0] + [s[1].stop - s[1].start for s in spans])
    size = np.bincount(lab, minlength=height.size)
    large = ((size > BIHARMONIC_BLOCK_CELLS) | (np.minimum(height, width) > BIHARMONIC_BLOCK_SPAN))[lab]
    # small gaps: row-major when narrower than tall, else column-major (bandwidth ~ twice the short side)
    by_rows = (width <= height)[lab]
    major = np.where(by_rows, r, c)
    minor = np.where(by_rows, c, r)
    w = BIHARMONIC_WINDOW
    window = np.where(large, np.floor_divide(origin[0] - r + shift, w) * 1_000_003
                      + np.floor_divide(origin[1] + c + shift, w), -1)
    major = np.where(large, r, major)
    minor = np.where(large, c, minor)
    whole = np.zeros(known.shape, dtype=bool)
    whole.ravel()[cells[~large]] = True
    order = np.lexsort((minor, major, window, lab))
    cells, lab, window = cells[order], lab[order], window[order]
    starts = np.flatnonzero(np.r_[True, (lab[1:] != lab[:-1]) | (window[1:] != window[:-1])])
    return _ThinPlatePlan(cells, np.r_[starts, cells.size].astype(np.int64), whole, bool(large.any()))


THIN_PLATE_FACTOR_ENTRIES = 16  # thin-plate factors are kept while they hold at most this many numbers per cell


class _ThinPlateEntry:
    """A thin-plate plan of :class:`_FillCache` for one mask, with what is kept of it between passes."""

    def __init__(self, known: np.ndarray, reach: int, origin: tuple[int, int], plan: _ThinPlatePlan | None):
        self.known = known
        self.where = (reach, origin)
        self.plan = plan
        self.relax: np.ndarray | None = None  # the unknown cells whose harmonic values are read or kept
        self.ab_ptr: np.ndarray | None = None  # layout of the blocks' Cholesky factors
        self.factors: np.ndarray | None = None  # the factors, once computed (None: not kept)
        self.factored = False


class _FillCache:
    """The fills of the refinement passes (:func:`aerialmap.features.ground._refine`), reusing what
    depends only on a mask that did not change.

    The ground cells of a rebuild usually settle after a few passes; the distance transforms, labels and
    orderings of an unchanged mask are then the same, and so are the Cholesky factors of the thin-plate
    blocks (they depend on the cells, not on the values), so only the values are filled again. A plan
    without windows does not depend on the windows' shift and serves both shifts. Every result is the
    same bit for bit as the fills computed afresh (:func:`fill_gaps`, :func:`fill_gaps_biharmonic`).
    """

    def __init__(self) -> None:
        self._harmonic: tuple[np.ndarray, object] | None = None
        self._thin_plate: dict[tuple, _ThinPlateEntry] = {}

    def _harmonic_plan(self, known: np.ndarray):
        if self._harmonic is None or not np.array_equal(self._harmonic[0], known):
            self._harmonic = (known, _fill_plan(known))
        return self._harmonic[1]

    def harmonic(self, values: np.ndarray, known: np.ndarray, iterations: int) -> np.ndarray:
        """:func:`fill_gaps`."""
        return _fill_apply(values, self._harmonic_plan(known), iterations)

    def biharmonic(self, filled: np.ndarray, known: np.ndarray, *, reach: int, origin: tuple[int, int],
                   shift: int) -> np.ndarray:
        """:func:`fill_gaps_biharmonic`."""
        return self.solve_thin_plate(self.plan_thin_plate(known, reach, origin, shift), filled)

    def rebuild(self, values: np.ndarray, known: np.ndarray, iterations: int, *, reach: int,
                origin: tuple[int, int], shift: int) -> np.ndarray:
        """``biharmonic(harmonic(values, known, iterations), known, ...)``, bit for bit, with the harmonic
        fill computed only in the gaps whose values the thin-plate fill reads or keeps."""
        entry = self.plan_thin_plate(known, reach, origin, shift)
        return self.solve_thin_plate(entry, self.harmonic_where_read(values, known, iterations, entry))

    def plan_thin_plate(self, known: np.ndarray, reach: int, origin: tuple[int, int],
                        shift: int) -> _ThinPlateEntry:
        key = (reach, origin, shift)
        entry = self._thin_plate.get(key)
        if entry is not None and np.array_equal(entry.known, known):
            return entry
        for other in self._thin_plate.values():  # a plan without windows serves every shift
            if (other.where == (reach, origin) and (other.plan is None or not other.plan.windowed)
                    and np.array_equal(other.known, known)):
                self._thin_plate[key] = other
                return other
        entry = self._thin_plate[key] = _ThinPlateEntry(known, reach, origin,
                                                        _biharmonic_plan(known, reach, origin, shift))
        return entry

    def harmonic_where_read(self, values: np.ndarray, known: np.ndarray, iterations: int,
                            entry: _ThinPlateEntry) -> np.ndarray:
        """The harmonic fill, but in the gaps (4-connected unknown cells: the relaxation couples nothing
        else) whose cells are all solved whole by ``entry``, whose values nothing reads and the solve
        replaces, the values are left as they are."""
        if entry.plan is None:
            return _fill_apply(values, self._harmonic_plan(known), iterations)
        if entry.relax is None:
            unknown = ~known
            read = unknown & ~entry.plan.whole
            if read.any():
                from scipy import ndimage

                labels, _ = ndimage.label(unknown)
                read = np.isin(labels, np.unique(labels[read])) & unknown
            entry.relax = np.ascontiguousarray(np.argwhere(read), dtype=np.int64)
        if entry.relax.shape[0] == 0:
            return values  # every unknown cell is solved whole (the solve copies)
        ri, ci, _ = self._harmonic_plan(known)
        out = values[ri, ci]
        if iterations > 0:
            jacobi_relax(out, entry.relax, int(iterations))
        return out

    def solve_thin_plate(self, entry: _ThinPlateEntry, filled: np.ndarray) -> np.ndarray:
        out = np.array(filled, dtype=np.float64)
        plan = entry.plan
        if plan is None:
            return out
        threads = numba.get_num_threads()  # the factors do not depend on it
        if entry.ab_ptr is None:
            entry.ab_ptr = thin_plate_layout(out, plan.cells, plan.block_ptr, threads)
            if entry.ab_ptr[-1] <= THIN_PLATE_FACTOR_ENTRIES * out.size:
                entry.factors = np.zeros(int(entry.ab_ptr[-1]))
        if entry.factors is None:
            thin_plate_blocks(out, plan.cells, plan.block_ptr, threads)
        else:
            thin_plate_blocks_stored(out, plan.cells, plan.block_ptr, threads, entry.ab_ptr, entry.factors,
                                     entry.factored)
            entry.factored = True
        return out
