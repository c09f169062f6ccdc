"""Reading LAS/LAZ point clouds through laspy (lazrs backend), chunk by chunk.

The result is a :class:`PointCloud`: plain numpy arrays plus the CRS. Reading is chunked, so a bounding-box
query (a tile's halo) never holds more than one chunk of points it does not keep.
"""

from __future__ import annotations

import functools
import logging
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, fields, replace
from pathlib import Path

import laspy
import numpy as np

from ..crs import crs_equal, normalise_crs  # also re-exported: io.pointcloud.normalise_crs / crs_equal
from ..errors import AerialmapError, CRSError, MissingPathError, PointCloudError
from .early import read_helpers_on, release_mapping

log = logging.getLogger(__name__)

DEFAULT_CHUNK = 500_000  # points decoded at a time: enough LAZ chunks (50 k points) for every core, small buffers

try:  # the LAZ backend raises its own error type for truncated or corrupt chunks
    from lazrs import LazrsError as _LazrsError
except ImportError:  # pragma: no cover - lazrs is a dependency
    _LazrsError = laspy.errors.LaspyException

_READ_ERRORS = (laspy.errors.LaspyException, _LazrsError, OSError, ValueError, EOFError)


@dataclass
class PointCloud:
    """Points as plain arrays. Optional attributes are None when the file does not carry them."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    intensity: np.ndarray | None = None
    rgb: np.ndarray | None = None  # (N, 3) uint16 as stored in the file
    return_number: np.ndarray | None = None
    number_of_returns: np.ndarray | None = None
    classification: np.ndarray | None = None
    crs: str | None = None

    def __len__(self) -> int:
        return int(self.x.shape[0])

    def _array_fields(self) -> list[str]:
        return [f.name for f in fields(self) if f.name != "crs"]

    def subset(self, mask_or_index: np.ndarray) -> PointCloud:
        """The points selected by a boolean mask or an index array."""
        kw = {}
        for name in self._array_fields():
            a = getattr(self, name)
            kw[name] = None if a is None else a[mask_or_index]
        return PointCloud(crs=self.crs, **kw)

    def with_crs(self, crs: str | None) -> PointCloud:
        return replace(self, crs=crs)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        if len(self) == 0:
            raise PointCloudError("point cloud is empty: no bounds")
        return (float(self.x.min()), float(self.y.min()), float(self.x.max()), float(self.y.max()))

    @staticmethod
    def concat(parts: list[PointCloud]) -> PointCloud:
        """Concatenate clouds; an attribute missing in any part is dropped."""
        if not parts:
            raise PointCloudError("no point clouds to concatenate")
        kw = {}
        for name in parts[0]._array_fields():
            arrs = [getattr(p, name) for p in parts]
            kw[name] = None if any(a is None for a in arrs) else np.concatenate(arrs)
        crs = next((p.crs for p in parts if p.crs), None)
        return PointCloud(crs=crs, **kw)


@dataclass(frozen=True)
class LasInfo:
    """What a LAS/LAZ header says, read without touching the points."""

    path: Path
    count: int
    bounds: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax
    zrange: tuple[float, float]
    crs: str | None
    version: str
    point_format: int
    has_rgb: bool


def _header_crs(header, path: Path) -> str | None:
    wkt = [v for v in header.vlrs if isinstance(v, laspy.vlrs.known.WktCoordinateSystemVlr)]
    if wkt and not any(v.string.strip(" \0'\"") for v in wkt) and not header.vlrs.get("GeoKeyDirectoryVlr"):
        return None  # only an empty WKT record (some writers store ''): no CRS, as if there were no record
    try:
        crs = header.parse_crs()
    except Exception as err:  # laspy raises several types for broken CRS VLRs
        warnings.warn(f"{path}: unreadable CRS record ({err}); pass --crs to set it", stacklevel=3)
        return None
    return None if crs is None else crs.to_wkt()


def crs_name(crs: str | None) -> str:
    """Short name of a CRS for messages: ``EPSG:2154``, else its name."""
    if crs is None:
        return "none"
    from pyproj import CRS

    try:
        c = CRS.from_user_input(crs)
    except Exception:  # noqa: BLE001 - any unparsable CRS is shown as given
        return crs[:40]
    epsg = c.to_epsg()
    return f"EPSG:{epsg}" if epsg else c.name


def _file_crs(header, path: Path, override: str | None, *, warn_replaced: bool) -> str | None:
    """The CRS of a file's points: ``override`` (checked against the coordinates) or the header's."""
    own = _header_crs(header, path)
    if override is None:
        return own
    from pyproj import CRS

    if CRS.from_user_input(override).is_geographic:
        lo, hi = header.mins, header.maxs
        if min(lo[0], lo[1]) < -360 or max(hi[0], hi[1]) > 360:
            raise CRSError(f"{path}: coordinates x {lo[0]:.0f}..{hi[0]:.0f}, y {lo[1]:.0f}..{hi[1]:.0f} are not "
                           f"degrees, so they cannot be in {crs_name(override)} (a geographic CRS); give the "
                           f"projected CRS the survey was delivered in (e.g. EPSG:2154)")
    if warn_replaced and own is not None and not crs_equal(own, override):
        warnings.warn(f"{path}: --crs {crs_name(override)} replaces the header's CRS {crs_name(own)}",
                      stacklevel=3)
    return override


_WARNED_CONVERSIONS: set[str] = set()


@functools.lru_cache(maxsize=64)
def _units(wkt: str) -> tuple[str, float, float, str | None]:
    """How coordinates in the CRS ``wkt`` become metres: ``(kind, xy factor, z factor, metre CRS)``.

    ``kind`` is ``metre`` (nothing to do), ``converted`` (a projected CRS in feet or another linear unit:
    coordinates times the factors are in the returned CRS, the same projection and datum with metre axes),
    ``geographic`` or ``geocentric`` (refused by the caller). Heights are taken in the vertical CRS's unit
    when the CRS has one, else in the horizontal unit (a LAS file in feet has its heights in feet).
    """
    from pyproj import CRS

    c = CRS.from_user_input(wkt)
    subs = c.sub_crs_list if c.is_compound else [c]
    horizontal = subs[0]
    if horizontal.is_bound:
        horizontal = horizontal.source_crs
    if horizontal.is_geographic:
        return "geographic", 1.0, 1.0, None
    if horizontal.is_geocentric:
        return "geocentric", 1.0, 1.0, None

    def factor(crs) -> float:
        axes = crs.axis_info
        return float(axes[0].unit_conversion_factor or 1.0) if axes else 1.0

    fxy = factor(horizontal)
    fz = factor(subs[1]) if len(subs) > 1 else fxy
    if fxy == 1.0 and fz == 1.0:
        return "metre", 1.0, 1.0, None
    j = c.to_json_dict()

    def metre_axes(node: dict) -> None:
        node = node.get("source_crs", node) if node.get("type") == "BoundCRS" else node
        for ax in (node.get("coordinate_system") or {}).get("axis", []):
            u = ax.get("unit")
            if isinstance(u, dict) and u.get("type") == "LinearUnit" or u in ("foot", "US survey foot"):
                ax["unit"] = "metre"

    for node in j.get("components", [j]):
        metre_axes(node)
    j.pop("id", None)
    j["name"] = f"{j.get('name', 'CRS')} (metre)"
    metric = CRS.from_json_dict(j)
    epsg = metric.to_epsg()  # the registered metre twin when there is one (EPSG:2994 -> 2993)
    return "converted", fxy, fz, (CRS.from_epsg(epsg) if epsg else metric).to_wkt()


def coordinate_frame(crs: str | None, path) -> tuple[str | None, tuple[float, float, float]]:
    """The CRS the points of a file in ``crs`` are given in, and the factors (x, y, z) turning the file's
    coordinates into it: a projected CRS in metres is kept (factors 1), one in feet (or another linear
    unit) is converted to metres; a geographic (degrees) or geocentric CRS raises :class:`CRSError`, since
    cells, heights and slopes are in metres."""
    if crs is None:
        return None, (1.0, 1.0, 1.0)
    kind, fxy, fz, metric = _units(crs)
    if kind == "geographic":
        raise CRSError(f"{path} is in {crs_name(crs)}, a geographic CRS (degrees), and cells, heights and "
                       f"slopes are in metres; reproject it to a projected CRS in metres first (e.g. pdal "
                       f"translate with filters.reprojection to the UTM zone), or pass --crs if the header's "
                       f"CRS is wrong")
    if kind == "geocentric":
        raise CRSError(f"{path} is in {crs_name(crs)}, a geocentric (Earth-centred XYZ) CRS; reproject it to a "
                       f"projected CRS in metres first")
    if kind == "metre":
        return crs, (1.0, 1.0, 1.0)
    if crs not in _WARNED_CONVERSIONS:
        _WARNED_CONVERSIONS.add(crs)
        warnings.warn(f"{path}: coordinates in {crs_name(crs)} are in feet or another non-metre unit (x, y times "
                      f"{fxy:.10g}, z times {fz:.10g} make metres); they are converted, and the outputs are in "
                      f"{crs_name(metric)}", stacklevel=3)
    return metric, (fxy, fxy, fz)


def header_factors(header, path) -> tuple[float, float, float]:
    """Factors (x, y, z) turning the coordinates of a file with this laspy header into those
    :func:`read_points` returns (1 unless its CRS is in feet; see :func:`coordinate_frame`)."""
    return coordinate_frame(_header_crs(header, Path(path)), path)[1]


def _open_error(path: Path, err: Exception) -> PointCloudError:
    return PointCloudError(
        f"cannot read {path}: {str(err).strip() or type(err).__name__}; the file is truncated, corrupt or not "
        f"LAS/LAZ (re-export or re-copy it)")


def _check_path(path) -> Path:
    p = Path(path)
    if not p.exists():
        raise MissingPathError(f"point cloud not found: {p} (check the path)")
    if p.is_dir():
        raise MissingPathError(f"{p} is a folder; give LAS/LAZ files (or use 'aerialmap run' for folders)")
    if p.stat().st_size == 0:
        raise PointCloudError(f"{p} is an empty file (0 bytes); re-export or re-copy it")
    check_header(p)
    return p


_VLR_MIN, _EVLR_MIN = 54, 60  # bytes of a VLR / EVLR header: each record takes at least that much
MAX_SCALE = 1e3  # a coordinate step beyond a kilometre is not a survey's
MAX_COORD = 1e9  # |x|, |y|, |z| of the header's bounds beyond 10^9 (25 times the equator) are not on Earth


def _corrupt(p: Path, what: str) -> PointCloudError:
    return PointCloudError(f"cannot read {p}: {what}; the file is truncated, corrupt or not LAS/LAZ (re-export "
                           f"or re-copy it)")


def short_file_error(p: Path, count: int, got: int) -> PointCloudError:
    """The error of a file holding fewer point records than its header counts."""
    return PointCloudError(
        f"{p}: its header counts {count:,} points but the file holds only {got:,}: it is truncated (cut short "
        f"while copied or written) or its header's count is wrong; re-copy or re-export it")


def check_header(path) -> None:
    """Refuse, from the 375 bytes of its public header and before laspy parses anything, a LAS/LAZ file
    whose header cannot be right: no LASF signature, sizes or offsets outside the file, more VLRs than the
    bytes before the points can hold (a garbage count otherwise has laspy read for minutes), EVLRs past the
    end, scales that are zero, non-finite or above :data:`MAX_SCALE`, bounds that are not finite or beyond
    :data:`MAX_COORD`, and (uncompressed LAS) fewer complete point records than the header's count.

    Raises :class:`PointCloudError` with one line naming the problem.
    """
    import math
    import struct

    p = Path(path)
    size = p.stat().st_size
    with open(p, "rb") as f:
        head = f.read(375)
    if len(head) < 227 or head[:4] != b"LASF":
        raise _corrupt(p, "no LAS header (it does not start with 'LASF')" if head[:4] != b"LASF"
                       else f"its header is cut short ({len(head)} bytes)")
    minor = head[25]
    header_size, offset_points, n_vlrs = struct.unpack_from("<HII", head, 94)
    fmt_byte, rec_len, legacy_count = struct.unpack_from("<BHI", head, 104)
    scales = struct.unpack_from("<3d", head, 131)
    offsets = struct.unpack_from("<3d", head, 155)
    bounds = struct.unpack_from("<6d", head, 179)  # max x, min x, max y, min y, max z, min z
    count, evlr_start, n_evlrs = legacy_count, 0, 0
    if minor >= 4 and len(head) >= 255:
        evlr_start, n_evlrs, count64 = struct.unpack_from("<QIQ", head, 235)
        count = count64 or legacy_count
    if header_size < 227 or header_size > offset_points or offset_points > size:
        raise _corrupt(p, f"its header's sizes do not fit the file (header {header_size} bytes, points at byte "
                          f"{offset_points:,}, file {size:,} bytes)")
    room = offset_points - header_size
    if n_vlrs * _VLR_MIN > room:
        raise _corrupt(p, f"its header lists {n_vlrs:,} VLRs but only {room:,} bytes lie between the header and "
                          f"the points (a VLR takes at least {_VLR_MIN})")
    if n_evlrs and (evlr_start < offset_points or evlr_start + n_evlrs * _EVLR_MIN > size):
        raise _corrupt(p, f"its header lists {n_evlrs:,} EVLRs at byte {evlr_start:,}, outside the file's "
                          f"{size:,} bytes")
    bad = [v for v in scales if not (math.isfinite(v) and 0 < abs(v) <= MAX_SCALE)]
    if bad:
        raise _corrupt(p, f"its header's coordinate scale {bad[0]!r} is not a usable step (a positive "
                          f"number up to {MAX_SCALE:g}, e.g. 0.01)")
    bad = [v for v in (*offsets, *bounds) if not (math.isfinite(v) and abs(v) <= MAX_COORD)]
    if bad:
        raise _corrupt(p, f"its header holds the coordinate {bad[0]!r} (offsets or bounds), which is not on "
                          f"Earth")
    compressed = bool(fmt_byte & 0xC0)
    if not compressed and rec_len and count:
        end = evlr_start if n_evlrs and evlr_start >= offset_points else size
        records = (end - offset_points) // rec_len
        if count > records:
            raise short_file_error(p, count, records)
    if compressed:
        _check_chunk_table(p, size, header_size, offset_points, n_vlrs)


_LASZIP_USER, _LASZIP_RECORD = b"laszip encoded", 22204
_CHUNK_MIN = 16  # bytes: a LAZ chunk holds at least its first point raw (20 bytes or more)


def _check_chunk_table(p: Path, size: int, header_size: int, offset_points: int, n_vlrs: int) -> None:
    """Refuse a chunked LAZ file whose chunk table lists more chunks than the file has bytes for: lazrs
    allocates the table from that count before reading it, and a garbage count (a file whose points were
    overwritten) aborted the whole process (a 63 GB allocation, SIGABRT) instead of raising. A table past
    the end (a truncated file) is left to lazrs, which cannot read a count there and raises."""
    import struct

    with open(p, "rb") as f:
        f.seek(header_size)
        compressor = None
        for _ in range(n_vlrs):  # the LASzip VLR: which compressor (only the chunked ones have a table)
            vh = f.read(_VLR_MIN)
            if len(vh) < _VLR_MIN:
                return  # laspy reports the VLRs cut short
            user, record, length = vh[2:18].rstrip(b"\0"), *struct.unpack_from("<HH", vh, 18)
            body = f.read(length)
            if user == _LASZIP_USER and record == _LASZIP_RECORD and len(body) >= 2:
                compressor = struct.unpack_from("<H", body)[0]
                break
        if compressor not in (2, 3):  # pointwise or not LASzip: no chunk table (laspy/lazrs decide)
            return
        f.seek(offset_points)
        raw = f.read(8)
        if len(raw) < 8:  # no points at all: laspy decides
            return
        start = struct.unpack("<q", raw)[0]
        if start == -1:  # written as a stream: the offset is the file's last 8 bytes
            f.seek(size - 8)
            start = struct.unpack("<q", f.read(8))[0]
        if not 0 <= start <= size - 8:  # past the end (a truncated file): lazrs fails to read it, cleanly
            return
        f.seek(start)
        _version, chunks = struct.unpack("<II", f.read(8))
    if chunks > (size - offset_points) // _CHUNK_MIN:
        raise _corrupt(p, f"its LAZ chunk table lists {chunks:,} chunks, more than its {size:,} bytes can hold")


def read_info(path, *, crs=None) -> LasInfo:
    """Header facts of a LAS/LAZ file: point count, bounds, CRS, format.

    The bounds and CRS are those of the points :func:`read_points` returns (in metres for a file in feet);
    ``crs`` is the CRS to use instead of (or when missing from) the header, as for :func:`read_points`.
    """
    from . import copc

    if copc.handles(path):  # a URL: its header by range requests
        return copc.read_info(path, crs=crs)
    p = _check_path(path)
    override = normalise_crs(crs)
    try:
        with laspy.open(p) as reader:
            h = reader.header
            has_rgb = "red" in set(h.point_format.dimension_names)
            own = _header_crs(h, p) if override is None else _file_crs(h, p, override, warn_replaced=False)
            frame, (fx, fy, fz) = coordinate_frame(own, p)
            return LasInfo(
                path=p, count=int(h.point_count),
                bounds=(float(h.mins[0]) * fx, float(h.mins[1]) * fy, float(h.maxs[0]) * fx, float(h.maxs[1]) * fy),
                zrange=(float(h.mins[2]) * fz, float(h.maxs[2]) * fz), crs=frame,
                version=f"{h.version.major}.{h.version.minor}", point_format=int(h.point_format.id),
                has_rgb=has_rgb)
    except AerialmapError:
        raise
    except _READ_ERRORS as err:
        raise _open_error(p, err) from None


def _laz_backend():
    """lazrs decoding on all cores when the parallel decoder is available (it is with the lazrs wheel)."""
    if laspy.LazBackend.LazrsParallel.is_available():
        return laspy.LazBackend.LazrsParallel
    return None


def _selection(classification: bool):
    """Layers of a LAS 1.4 (point formats 6-10) LAZ file the project reads; the others (GPS time, scan
    angle, user data, point source, NIR, waveform, extra bytes) are skipped by the decoder."""
    ds = laspy.DecompressionSelection
    sel = ds.XY_RETURNS_CHANNEL | ds.Z | ds.INTENSITY | ds.RGB
    return sel | ds.CLASSIFICATION if classification else sel


def _open(p: Path, classification: bool = True):
    try:
        return laspy.open(p, laz_backend=_laz_backend(), decompression_selection=_selection(classification))
    except AerialmapError:
        raise
    except _READ_ERRORS as err:
        raise _open_error(p, err) from None


def _chunks(reader, chunk_size: int, path: Path | None = None):
    """Decoded point records, ``chunk_size`` at a time (``read_points`` lets the parallel decoder work on
    many LAZ chunks at once, unlike laspy's chunk iterator)."""
    total = remaining = int(reader.header.point_count)
    while remaining > 0:
        pts = reader.read_points(min(chunk_size, remaining))
        if len(pts) == 0:
            raise short_file_error(path or Path("the file"), total, total - remaining)
        remaining -= len(pts)
        yield pts


def _chunks_reusing(reader, chunk_size: int, path: Path | None = None):
    """Like :func:`_chunks`, but LAZ records are decoded into one buffer reused for every chunk (fresh
    memory for each chunk costs page faults, which on some machines cost more than the decoding). Each
    yielded record is valid only until the next one is decoded."""
    from laspy._compression.lazrsbackend import LazrsPointReader
    from laspy.point.record import ScaleAwarePointRecord

    src = reader.point_source
    dec = getattr(src, "decompressor", None) if isinstance(src, LazrsPointReader) else None
    if dec is None:
        yield from _chunks(reader, chunk_size, path)
        return
    h = reader.header
    dtype = h.point_format.dtype()
    remaining = int(h.point_count)
    buf = np.empty(min(chunk_size, max(remaining, 1)) * dtype.itemsize, dtype=np.uint8)
    while remaining > 0:
        m = min(chunk_size, remaining)
        view = buf[:m * dtype.itemsize]
        dec.decompress_many(view)
        remaining -= m
        yield ScaleAwarePointRecord(view.view(dtype), h.point_format, h.scales, h.offsets)


def iter_points(path, *, bbox: tuple[float, float, float, float] | None = None, crs=None,
                chunk_size: int = DEFAULT_CHUNK) -> Iterator[PointCloud]:
    """Yield the points of a LAS/LAZ file chunk by chunk, optionally only those inside ``bbox``.

    Parameters
    ----------
    path : path-like
        LAS or LAZ file (1.2 - 1.4, point formats 0 - 10).
    bbox : (xmin, ymin, xmax, ymax), optional
        Keep only points with ``xmin <= x < xmax`` and ``ymin <= y < ymax``.
    crs : optional
        CRS to use instead of (or when missing from) the header.
    chunk_size : int
        Points decoded at a time.
    """
    from . import copc

    if copc.handles(path, bbox=bbox):  # a URL, or a local COPC file read by box
        yield from copc.iter_points(path, bbox=bbox, crs=crs, chunk_size=chunk_size)
        return
    p = _check_path(path)
    override = normalise_crs(crs)
    reader = _open(p)
    with reader:
        h = reader.header
        file_crs, f = coordinate_frame(_file_crs(h, p, override, warn_replaced=False), p)
        dims = set(h.point_format.dimension_names)
        if bbox is not None:
            lo, hi = h.mins[:2] * f[:2], h.maxs[:2] * f[:2]
            if hi[0] < bbox[0] or lo[0] >= bbox[2] or hi[1] < bbox[1] or lo[1] >= bbox[3]:
                return
        try:
            for pts in _chunks(reader, chunk_size, p):
                cloud = _empty_cloud(len(pts), dims, file_crs)
                _fill_from_records(pts.array, h, cloud, slice(0, len(pts)), f)
                if bbox is not None:
                    keep = (cloud.x >= bbox[0]) & (cloud.x < bbox[2]) & (cloud.y >= bbox[1]) & (cloud.y < bbox[3])
                    if not keep.all():
                        cloud = cloud.subset(keep)
                yield cloud
        except AerialmapError:
            raise
        except _READ_ERRORS as err:
            raise _open_error(p, err) from None


_NO_U8 = np.zeros(0, dtype=np.uint8)  # placeholders of fields a file lacks (fill_records skips them)
_NO_U16 = np.zeros(0, dtype=np.uint16)
_NO_RGB = np.zeros((0, 3), dtype=np.uint16)


def _empty_cloud(n: int, dims: set[str], crs: str | None) -> PointCloud:
    """A cloud of ``n`` uninitialised points with the arrays of the fields in ``dims``."""
    return PointCloud(
        x=np.empty(n), y=np.empty(n), z=np.empty(n),
        intensity=np.empty(n, dtype=np.uint16) if "intensity" in dims else None,
        rgb=np.empty((n, 3), dtype=np.uint16) if {"red", "green", "blue"} <= dims else None,
        return_number=np.empty(n, dtype=np.uint8) if "return_number" in dims else None,
        number_of_returns=np.empty(n, dtype=np.uint8) if "number_of_returns" in dims else None,
        classification=np.empty(n, dtype=np.uint8) if "classification" in dims else None,
        crs=crs)


def _fill_from_records(rec: np.ndarray, header, cloud: PointCloud, sl: slice,
                       factors: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> None:
    """Points ``sl`` of ``cloud`` from decoded records ``rec`` (the record array of a chunk), in one parallel
    pass: coordinates scaled (bit for bit laspy's; times ``factors`` too, for a file in feet),
    attributes copied, packed bit fields unpacked."""
    from laspy.point.dims import COMPOSED_FIELDS

    from ._read_kernels import fill_records

    # values packed in a byte with others (return numbers; classes of formats 0-5): (record field, mask)
    bit_fields = {sub.name: (field, sub.mask)
                  for field, subs in COMPOSED_FIELDS.get(header.point_format.id, {}).items() for sub in subs}
    args = []
    for name in ("return_number", "number_of_returns", "classification"):
        out = getattr(cloud, name)
        field, mask = bit_fields.get(name, (name, 0xFF))
        args += ([rec[field], mask, (mask & -mask).bit_length() - 1, out[sl]] if out is not None
                 else [_NO_U8, 0, 0, _NO_U8])
    scales = np.asarray(header.scales, dtype=np.float64)
    offsets = np.asarray(header.offsets, dtype=np.float64)
    if factors != (1.0, 1.0, 1.0):
        f = np.asarray(factors, dtype=np.float64)
        scales, offsets = scales * f, offsets * f
    fill_records(rec["X"], rec["Y"], rec["Z"], scales, offsets, cloud.x[sl], cloud.y[sl], cloud.z[sl],
                 *((rec["intensity"], cloud.intensity[sl]) if cloud.intensity is not None else (_NO_U16, _NO_U16)),
                 *((rec["red"], rec["green"], rec["blue"], cloud.rgb[sl]) if cloud.rgb is not None
                   else (_NO_U16, _NO_U16, _NO_U16, _NO_RGB)),
                 *args)


def _read_whole(p: Path, crs, chunk_size: int, classification: bool = True) -> PointCloud:
    """All points of a file into arrays allocated once from the header's count (no concatenation copy),
    filled straight from the decoded records (coordinates scaled in place)."""
    override = normalise_crs(crs)
    reader = _open(p, classification)
    with reader:
        h = reader.header
        file_crs, f = coordinate_frame(_file_crs(h, p, override, warn_replaced=True), p)
        dims = set(h.point_format.dimension_names)
        if not classification:
            dims.discard("classification")
        total = int(h.point_count)
        cloud = _empty_cloud(total, dims, file_crs)
        n = 0
        try:
            for pts in _chunks_reusing(reader, chunk_size, p):
                m = len(pts)
                if n + m > total:
                    raise PointCloudError(f"cannot read {p}: more points than its header's count {total}; the "
                                          f"header is corrupt (re-export the file)")
                _fill_from_records(pts.array, h, cloud, slice(n, n + m), f)
                n += m
                del pts
        except AerialmapError:
            raise
        except _READ_ERRORS as err:
            raise _open_error(p, err) from None
    if n < total:  # a LAZ file whose chunks end before its header's count
        raise short_file_error(p, total, n)
    return cloud


#: LAZ files from this many points are decoded by a helper process when read through :func:`start_read`
HELPER_MIN_POINTS = 1_000_000
_HELPER_SLOTS = 16  # at most this many chunks of decoded records in the shared memory (the helper's lead)

# the helper process (``python -c``; imports lazrs only): decodes the file's chunks into the slots of the
# shared memory ``fd``, writes each chunk's point count (int64) to stdout, and reuses a slot once a byte
# on stdin says the reader is done with it; an error is -1 and its text
_HELPER_CODE = r"""
import mmap, os, signal, struct, sys
signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the reader's: it stops this process
sys.path.insert(0, sys.argv.pop(1))
import lazrs
path, offset, count, size, chunk, slots, sel, fd, vlr = sys.argv[1:]
offset, count, size, chunk, slots, sel, fd = map(int, (offset, count, size, chunk, slots, sel, fd))
out = os.fdopen(1, "wb", buffering=0)
tokens = os.fdopen(0, "rb", buffering=0)
try:
    view = memoryview(mmap.mmap(fd, slots * chunk * size))
    with open(path, "rb") as f:
        f.seek(offset)
        dec = lazrs.ParLasZipDecompressor(f, bytes.fromhex(vlr), lazrs.DecompressionSelection(sel))
        done = i = 0
        while done < count:
            m = min(chunk, count - done)
            if i >= slots and len(tokens.read(1)) != 1:
                break
            at = (i % slots) * chunk * size
            dec.decompress_many(view[at:at + m * size])
            out.write(struct.pack("<q", m))
            done += m
            i += 1
except BaseException as err:
    try:
        out.write(struct.pack("<q", -1) + repr(err).encode()[:2000])
    except OSError:
        pass  # the reader is gone (killed, or stopped us): nothing to tell
"""


def _is_url(path) -> bool:
    """:func:`aerialmap.io.remote.is_url`, without importing the remote readers (a local file's read never
    needs them)."""
    return isinstance(path, str) and path[:8].lower().startswith(("http://", "https://"))


@functools.lru_cache(maxsize=1)
def _early_selection_matches() -> bool:
    """Whether the fields the early decoders select (:data:`~aerialmap.io.early.SELECTION`, named without
    laspy) are those :func:`iter_points` decodes (a constant: checked once per process)."""
    from .early import selection_bits

    return selection_bits() == _lazrs_bits(_selection(True))


def _lazrs_bits(selection) -> int:
    """The lazrs selection bits of a laspy :class:`~laspy.DecompressionSelection` (as its ``to_lazrs``)."""
    import lazrs

    ds = laspy.DecompressionSelection
    names = {ds.XY_RETURNS_CHANNEL: "XY_RETURNS_CHANNEL", ds.Z: "Z", ds.CLASSIFICATION: "CLASSIFICATION",
             ds.FLAGS: "FLAGS", ds.INTENSITY: "INTENSITY", ds.SCAN_ANGLE: "SCAN_ANGLE", ds.USER_DATA: "USER_DATA",
             ds.POINT_SOURCE_ID: "POINT_SOURCE_ID", ds.GPS_TIME: "GPS_TIME", ds.RGB: "RGB", ds.NIR: "NIR",
             ds.WAVEPACKET: "WAVEPACKET", ds.ALL_EXTRA_BYTES: "ALL_EXTRA_BYTES"}
    bits = lazrs.SELECTIVE_DECOMPRESS_XY_RETURNS_CHANNEL
    for variant, name in names.items():
        if selection.is_set(variant):
            bits |= getattr(lazrs, f"SELECTIVE_DECOMPRESS_{name}")
    return int(bits)


def _spawn_lazrs_helper(code: str, fd: int, *args: str):
    """Start ``python -S -c code SITE *args`` with the file descriptor ``fd`` passed on and pipes for stdin
    and stdout (unbuffered). ``-S``: no site initialisation (the .pth files cost more than the helper's own
    start); ``SITE`` is where this process found lazrs, which the code puts first on its path."""
    import subprocess
    import sys

    from .early import lazrs_site

    return subprocess.Popen([sys.executable, "-S", "-c", code, lazrs_site(), *args], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, pass_fds=(fd,), bufsize=0)


class _HelperFailed(Exception):
    """The helper process could not decode the file (the file is then read in this process)."""


class _DecodeHelper:
    """A process decoding a LAZ file's records into shared memory (:func:`start_read`).

    lazrs holds the GIL while it decodes, so in this process nothing else (imports, loading numba's kernels,
    the model) would run meanwhile; the helper decodes on every core while this process gets on with those,
    then fills the cloud from each decoded chunk as it arrives.
    """

    def __init__(self, p: Path, header, classification: bool, chunk_size: int):
        import os

        if not hasattr(os, "memfd_create") or not laspy.LazBackend.LazrsParallel.is_available():
            raise _HelperFailed("no shared memory or parallel lazrs here")
        h = self.header = header
        if not h.are_points_compressed or int(h.point_count) < HELPER_MIN_POINTS:
            raise _HelperFailed("not a large LAZ file")
        vlr = h.vlrs[h.vlrs.index("LasZipVlr")].record_data
        self.size = h.point_format.dtype().itemsize
        self.count = int(h.point_count)
        offset = int(h.offset_to_point_data)
        import lazrs

        if lazrs.LazVlr(vlr).item_size() != self.size:
            raise _HelperFailed("record size of the LAZ record differs from the point format's")
        self.chunk = min(chunk_size, self.count)
        self.slots = min(_HELPER_SLOTS, -(-self.count // self.chunk))
        nbytes = self.slots * self.chunk * self.size
        self.fd = os.memfd_create("aerialmap-decode")
        self.proc = None
        try:
            os.ftruncate(self.fd, nbytes)
            import mmap

            self.mem = mmap.mmap(self.fd, nbytes)
            self.proc = _spawn_lazrs_helper(
                _HELPER_CODE, self.fd, str(p), str(offset), str(self.count), str(self.size), str(self.chunk),
                str(self.slots), str(_lazrs_bits(_selection(classification))), str(self.fd), vlr.hex())
        except BaseException:
            self.close()
            raise

    def records(self, header) -> Iterator:
        """The decoded records, chunk by chunk (each valid until the next is asked for)."""
        import struct

        from laspy.point.record import ScaleAwarePointRecord

        dtype = header.point_format.dtype()
        buf = np.frombuffer(self.mem, dtype=np.uint8)
        n_chunks = -(-self.count // self.chunk)
        done = i = 0
        while done < self.count:
            head = self.proc.stdout.read(8)
            m = struct.unpack("<q", head)[0] if len(head) == 8 else -1
            if m <= 0:
                rest = self.proc.stdout.read() if len(head) == 8 else b""
                raise _HelperFailed(rest.decode(errors="replace") or "the helper process ended early")
            at = (i % self.slots) * self.chunk * self.size
            yield ScaleAwarePointRecord(buf[at:at + m * self.size].view(dtype), header.point_format,
                                        header.scales, header.offsets)
            done += m
            if i + self.slots < n_chunks:  # that slot is free again, for chunk i + slots
                try:
                    self.proc.stdin.write(b"\x01")
                except OSError as err:  # the helper ended (its error, if any, is read next)
                    raise _HelperFailed(f"the helper process ended early ({err})") from None
            i += 1

    def close(self) -> None:
        if self.proc is not None:
            for f in (self.proc.stdin, self.proc.stdout):
                try:
                    f.close()
                except OSError:
                    pass
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.wait()
            self.proc = None
        release_mapping(self)


class PendingRead:
    """A whole-file read started by :func:`start_read`; :meth:`result` returns what :func:`read_points`
    would.

    With a helper process, :meth:`result` fills the cloud's arrays from the chunks it has decoded meanwhile
    (up to :data:`_HELPER_SLOTS` chunks ahead; then the rest as they arrive) and makes the header's checks
    and warnings, as :func:`read_points` makes them. (Filling in a thread while this process imports was
    measured slower: the two threads contend for the GIL.)"""

    def __init__(self, path, crs, classification: bool, chunk_size: int):
        self.path, self.crs, self.classification, self.chunk_size = path, crs, classification, chunk_size
        self._helper: _DecodeHelper | None = None
        if _is_url(path):
            return
        if not read_helpers_on():  # off (e.g. to measure without it)
            return
        try:
            p = _check_path(path)
            with warnings.catch_warnings():  # result() warns, as read_points, once the points are read
                warnings.simplefilter("ignore")
                with laspy.open(p) as reader:  # the header only (the point reader is created lazily)
                    header = reader.header
                    own = _file_crs(header, p, normalise_crs(crs), warn_replaced=False)
            if own is not None and _units(own)[0] != "metre":
                raise _HelperFailed("coordinates not in metres")  # converted (and warned about) by read_points
            self._helper = _DecodeHelper(p, header, classification, chunk_size)
        except Exception as err:  # noqa: BLE001 - only a head start: result() reads (and reports) as usual
            log.debug("no helper process for %s: %s", path, err)

    @property
    def helped(self) -> bool:
        """True when a helper process decodes the file."""
        return self._helper is not None

    def _fill(self, helper: _DecodeHelper) -> PointCloud:
        """The cloud from every chunk the helper decodes (its CRS is set by :meth:`result`)."""
        h, n = helper.header, 0
        dims = set(h.point_format.dimension_names)
        if not self.classification:
            dims.discard("classification")
        cloud = _empty_cloud(int(h.point_count), dims, None)
        for pts in helper.records(h):
            m = len(pts)
            _fill_from_records(pts.array, h, cloud, slice(n, n + m))
            n += m
            del pts
        if n != len(cloud):
            raise _HelperFailed(f"{n} points decoded of {len(cloud)}")
        return cloud

    def result(self, *, allow_empty: bool = False, warn_missing_crs: bool = True) -> PointCloud:
        """The points (as :func:`read_points` with the arguments of :func:`start_read`)."""
        helper, self._helper = self._helper, None
        if helper is not None:
            try:
                cloud = self._fill(helper)
            except _HelperFailed as err:
                log.debug("helper process failed on %s (%s): reading it here", self.path, err)
                cloud = None
            finally:
                helper.close()
            if cloud is not None:
                # the header's checks and warnings, as read_points makes them (the CRS given replacing the
                # header's, the coordinate frame)
                p = Path(self.path)
                file_crs, f = coordinate_frame(_file_crs(helper.header, p, normalise_crs(self.crs),
                                                         warn_replaced=True), p)
                if f == (1.0, 1.0, 1.0):
                    cloud.crs = file_crs
                    return finish_read(cloud, p, allow_empty=allow_empty, warn_missing_crs=warn_missing_crs)
                del cloud
        return read_points(self.path, crs=self.crs, chunk_size=self.chunk_size, allow_empty=allow_empty,
                           warn_missing_crs=warn_missing_crs, classification=self.classification)

    def close(self) -> None:
        """Stop the helper process (a read not wanted after all)."""
        if self._helper is not None:
            self._helper.close()
            self._helper = None


def start_read(path, *, crs=None, classification: bool = True, chunk_size: int = DEFAULT_CHUNK) -> PendingRead:
    """Start reading a whole LAS/LAZ file: a large LAZ file is decoded from now on by a helper process
    (:data:`HELPER_MIN_POINTS`), so this process can import and load what it needs meanwhile; take the
    points with :meth:`PendingRead.result` (the same cloud, bit for bit, and the same errors as
    :func:`read_points`). Other files, or when no helper can start, are read by ``result()`` itself;
    ``AERIALMAP_READ_HELPER=0`` in the environment turns the helper off."""
    return PendingRead(path, crs, classification, chunk_size)


def read_points(path, *, bbox=None, crs=None, chunk_size: int = DEFAULT_CHUNK, allow_empty: bool = False,
                warn_missing_crs: bool = True, classification: bool = True) -> PointCloud:
    """Read a LAS/LAZ file (or the part of it inside ``bbox``) into a :class:`PointCloud`.

    Raises :class:`PointCloudError` for a corrupt, truncated or empty file, one whose header counts more
    points than it holds (an error, not a partial read), a malformed header (:func:`check_header`), or one
    with zero points (unless ``allow_empty``); :class:`CRSError` for a geographic or geocentric CRS.
    Coordinates in feet (or another linear unit) are converted to metres, the CRS to its metre twin
    (:func:`coordinate_frame`). Warns when the file has no CRS and none was given. ``classification=False`` skips the
    file's classes (not needed to apply a model; LAS 1.4 LAZ files then skip decoding them too).
    """
    if isinstance(path, str) or bbox is not None:  # a URL is a str; a Path read whole skips io.copc's import
        from . import copc

        if copc.handles(path, bbox=bbox):  # a URL, or a local COPC file read by box
            return copc.read_points(path, bbox=bbox, crs=crs, allow_empty=allow_empty,
                                    warn_missing_crs=warn_missing_crs, classification=classification)
    p = _check_path(path)
    if bbox is None:
        cloud = _read_whole(p, crs, chunk_size, classification)
    else:
        parts = list(iter_points(p, bbox=bbox, crs=crs, chunk_size=chunk_size))
        if parts:
            cloud = parts[0] if len(parts) == 1 else PointCloud.concat(parts)
        else:
            empty = np.zeros(0)
            frame = coordinate_frame(normalise_crs(crs), p)[0] if crs else read_info(p).crs
            cloud = PointCloud(x=empty, y=empty.copy(), z=empty.copy(), crs=frame)
    return finish_read(cloud, p, bbox=bbox, allow_empty=allow_empty, warn_missing_crs=warn_missing_crs)


def finish_read(cloud: PointCloud, name, *, bbox=None, allow_empty: bool = False,
                warn_missing_crs: bool = True) -> PointCloud:
    """The rules every reader applies to what it read (this module's and :mod:`.copc`'s): no points is an error
    (unless ``allow_empty``), all-zero colour channels are dropped, a missing CRS is warned about."""
    if len(cloud) == 0 and not allow_empty:
        where = " inside the requested bounds" if bbox is not None else ""
        raise PointCloudError(f"{name} holds no points{where}; remove it from the inputs")
    if cloud.rgb is not None and len(cloud) and not cloud.rgb.any():
        log.info("%s: colour channels are all zero; colour features are dropped", name)
        cloud.rgb = None
    if cloud.crs is None and warn_missing_crs:
        warnings.warn(f"{name} has no CRS in its header; outputs will have none (pass --crs EPSG:XXXX to set it)",
                      stacklevel=3)
    return cloud


def write_las(path, cloud: PointCloud, *, point_format: int = 3, scale: float = 0.001) -> Path:
    """Write a :class:`PointCloud` as LAS/LAZ (by suffix), atomically. Used by tests and the synthetic survey."""
    from ..util import atomic_path

    p = Path(path)
    fmt = point_format
    if cloud.rgb is not None and fmt not in (2, 3, 5, 7, 8, 10):
        fmt = 3 if fmt < 6 else 7
    header = laspy.LasHeader(point_format=fmt, version="1.4" if fmt >= 4 else "1.2")
    header.scales = np.array([scale, scale, scale])
    if len(cloud):
        header.offsets = np.array([np.floor(cloud.x.min()), np.floor(cloud.y.min()), np.floor(cloud.z.min())])
    if cloud.crs:
        from pyproj import CRS

        header.add_crs(CRS.from_user_input(cloud.crs))
    las = laspy.LasData(header)
    las.x, las.y, las.z = cloud.x, cloud.y, cloud.z
    if cloud.intensity is not None:
        las.intensity = cloud.intensity
    if cloud.classification is not None:
        las.classification = cloud.classification
    if cloud.return_number is not None:
        las.return_number = cloud.return_number
    if cloud.number_of_returns is not None:
        las.number_of_returns = cloud.number_of_returns
    if cloud.rgb is not None:
        las.red, las.green, las.blue = cloud.rgb[:, 0], cloud.rgb[:, 1], cloud.rgb[:, 2]
    with atomic_path(p) as tmp:
        las.write(str(tmp), do_compress=p.suffix.lower() == ".laz")
    return p


# ---------------------------------------------------------------------------------------------- decode pool
#: files up to this many points (two LAZ chunks of 50 k) are decoded by a :class:`DecodePool` helper;
#: larger ones in this process, whose parallel decoder already uses every core on their many chunks (the
#: 200 m tiles' stores, 420-510 k points each, measured no faster with the helpers: 1.22-1.65 s either way)
POOL_MAX_POINTS = 100_000

# a pool helper (``python -S -c``; imports lazrs only): serves requests read from stdin, one line each
# (path in hex, offset, count, record size, selection bits, shared memory size, LAZ VLR in hex), decoding
# the whole file into the start of the shared memory ``fd``; answers the point count (int64), or -1, the
# length of the error's text (int64) and the text
_POOL_CODE = r"""
import mmap, os, signal, struct, sys
signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the pool's owner's: it stops this process
sys.path.insert(0, sys.argv.pop(1))
import lazrs
fd = int(sys.argv[1])
out = os.fdopen(1, "wb", buffering=0)
mem, view, cap = None, None, 0
for line in sys.stdin.buffer:
    try:
        path, offset, count, size, sel, size_mem, vlr = line.split()
        offset, count, size, sel, size_mem = map(int, (offset, count, size, sel, size_mem))
        if size_mem != cap:  # the owner grew the shared memory
            if view is not None:
                view.release()
                mem.close()
            mem, cap = mmap.mmap(fd, size_mem), size_mem
            view = memoryview(mem)
        with open(bytes.fromhex(path.decode()).decode("utf-8", "surrogateescape"), "rb") as f:
            f.seek(offset)
            dec = lazrs.ParLasZipDecompressor(f, bytes.fromhex(vlr.decode()), lazrs.DecompressionSelection(sel))
            dec.decompress_many(view[:count * size])
        out.write(struct.pack("<q", count))
    except Exception as err:
        text = repr(err).encode()[:2000]
        out.write(struct.pack("<qq", -1, len(text)) + text)
"""


class _PoolHelper:
    """One long-lived decoding process of a :class:`DecodePool` and its shared memory."""

    def __init__(self):
        import mmap
        import os

        self.fd, self.proc, self.mem, self.cap = -1, None, None, 1 << 20
        self.fd = os.memfd_create("aerialmap-pool")
        try:
            os.ftruncate(self.fd, self.cap)
            self.mem = mmap.mmap(self.fd, self.cap)
            self.proc = _spawn_lazrs_helper(_POOL_CODE, self.fd, str(self.fd))
        except BaseException:
            self.close()
            raise

    def decode(self, p: Path, header, selection_bits: int) -> np.ndarray:
        """The file's records decoded by the helper (a view of the shared memory, valid until the next
        call); raises :class:`_HelperFailed` when the helper could not decode them."""
        import mmap
        import os
        import struct

        size = header.point_format.dtype().itemsize
        count = int(header.point_count)
        need = count * size
        if need > self.cap:
            cap = max(need, 2 * self.cap)
            self.mem.close()
            os.ftruncate(self.fd, cap)
            self.mem, self.cap = mmap.mmap(self.fd, cap), cap
        vlr = header.vlrs[header.vlrs.index("LasZipVlr")].record_data
        line = (f"{os.fsencode(p).hex()} {int(header.offset_to_point_data)} {count} {size} {selection_bits} "
                f"{self.cap} {vlr.hex()}\n").encode()
        try:
            self.proc.stdin.write(line)
            head = self.proc.stdout.read(8)
        except OSError as err:
            raise _HelperFailed(f"the helper process ended ({err})") from None
        m = struct.unpack("<q", head)[0] if len(head) == 8 else None
        if m is None:
            raise _HelperFailed("the helper process ended")
        if m != count:
            text = b""
            if m == -1:
                n = self.proc.stdout.read(8)
                text = self.proc.stdout.read(struct.unpack("<q", n)[0]) if len(n) == 8 else b""
            raise _HelperFailed(text.decode(errors="replace") or f"{m} points decoded of {count}")
        return np.frombuffer(self.mem, dtype=np.uint8, count=need).view(header.point_format.dtype())

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def close(self) -> None:
        if self.proc is not None:
            for f in (self.proc.stdin, self.proc.stdout):
                try:
                    f.close()  # stdin closed: the helper's loop ends
                except OSError:
                    pass
            try:
                self.proc.wait(timeout=2)
            except Exception:  # noqa: BLE001 - stuck: stopped
                self.proc.kill()
                self.proc.wait()
            self.proc = None
        release_mapping(self)


class DecodePool:
    """A few long-lived helper processes decoding small LAZ files for threads of this process.

    lazrs holds the GIL while it decodes, and a file of one LAZ chunk decodes on one core, so two threads
    decoding small files in this process run one file at a time; :meth:`read` has a helper decode the file
    (``python -S``, spawned, not forked: safe beside threads in GDAL) while this process fills, sorts and
    writes the previous one. Each caller thread takes a free helper (at most ``size`` at once). The cloud is
    the one :func:`iter_points` gives (concatenated), bit for bit, with its errors: a file the helper cannot
    decode, a LAS file, one in feet or a large one is read by :func:`iter_points` in this process; a helper
    that fails to start or dies is not used again. ``AERIALMAP_READ_HELPER=0`` turns the helpers off.
    """

    def __init__(self, size: int = 2, *, early=None):
        import os
        import queue

        self._free: queue.Queue = queue.Queue()
        self._all: list[_PoolHelper] = []
        self._early = early  # an aerialmap.io.early.EarlyReads (closed with the pool)
        self.helped = 0  # files decoded by a helper (of the pool or the early one)
        if not read_helpers_on():
            return
        if not hasattr(os, "memfd_create") or not laspy.LazBackend.LazrsParallel.is_available():
            return
        for _ in range(size):
            try:
                h = _PoolHelper()
            except Exception as err:  # noqa: BLE001 - no helper: files are read in this process
                log.debug("no decode helper: %s", err)
                break
            self._all.append(h)
            self._free.put(h)

    @property
    def size(self) -> int:
        """Helpers running, the early reads' included (0: every file is read in this process)."""
        return len(self._all) + (self._early.size if self._early is not None else 0)

    def __enter__(self) -> DecodePool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def read(self, path, *, crs=None) -> PointCloud:
        """All points of a LAS/LAZ file, as ``PointCloud.concat(list(iter_points(path, crs=crs)))``
        (an empty file: a cloud of no points); raises what :func:`iter_points` raises."""
        remote = _is_url(path)
        if self._early is not None and not remote:  # decoded before the run needed it
            cloud = self._read_early(_check_path(path), crs)
            if cloud is not None:
                return cloud
        if self._all and not remote:  # a URL is read (ranged or cached) by iter_points, in this process
            cloud = self._read_helped(_check_path(path), crs)
            if cloud is not None:
                return cloud
        return _all_points(path, crs)

    @staticmethod
    def _header(p: Path, crs, max_points: int | None):
        """``(header, crs)`` of a LAZ file a helper may decode (a local LAZ file, not COPC, of 1 to
        ``max_points`` points, in metres), or None to read it in this process."""
        from . import copc

        if copc.handles(p):
            return None
        try:  # (no warnings.catch_warnings: not thread-safe; the header warns as iter_points' would)
            with laspy.open(p) as reader:
                h = reader.header
            n = int(h.point_count)
            if not h.are_points_compressed or n <= 0 or (max_points is not None and n > max_points):
                return None
            file_crs, f = coordinate_frame(_file_crs(h, p, normalise_crs(crs), warn_replaced=False), p)
        except Exception:  # noqa: BLE001 - iter_points reads (and reports) it
            return None
        return (h, file_crs) if f == (1.0, 1.0, 1.0) else None

    @staticmethod
    def _cloud(rec: np.ndarray, h, file_crs) -> PointCloud:
        cloud = _empty_cloud(int(h.point_count), set(h.point_format.dimension_names), file_crs)
        _fill_from_records(rec, h, cloud, slice(0, len(cloud)))
        return cloud

    def _read_early(self, p: Path, crs) -> PointCloud | None:
        """The cloud of the records the early helper decoded (:mod:`aerialmap.io.early`), when they are
        those of the file's header as laspy reads it; else None (the file is read otherwise)."""
        got = self._early.take(p)
        if got is None:
            return None
        cloud = self.cloud_of_records(p, crs, got)
        if cloud is not None:
            self.helped += 1
        return cloud

    @classmethod
    def cloud_of_records(cls, p: Path, crs, got) -> PointCloud | None:
        """The cloud of records decoded ahead (an :class:`~aerialmap.io.early.EarlyRecords` or
        :class:`~aerialmap.io.early.DecodedRecords`, closed here) when they are those of the file's header
        as laspy reads it, with ``crs`` as :func:`iter_points` applies it; else None."""
        try:
            found = cls._header(p, crs, None)
            if found is None:
                return None
            h, file_crs = found
            vlr = h.vlrs[h.vlrs.index("LasZipVlr")].record_data
            if (got.count != int(h.point_count) or got.offset != int(h.offset_to_point_data)
                    or got.size != h.point_format.dtype().itemsize or got.vlr != bytes(vlr)
                    or not _early_selection_matches()):
                log.debug("early records of %s do not match its header: reading it here", p)
                return None
            rec = got.records(h.point_format.dtype())
            cloud = cls._cloud(rec, h, file_crs)
            del rec
            return cloud
        finally:
            got.close()

    def _read_helped(self, p: Path, crs) -> PointCloud | None:
        """The cloud decoded by a helper, or None to read the file in this process."""
        found = self._header(p, crs, POOL_MAX_POINTS)
        if found is None:
            return None
        h, file_crs = found
        helper = self._free.get()
        try:
            if not helper.alive:
                return None
            try:
                rec = helper.decode(p, h, _lazrs_bits(_selection(True)))
            except _HelperFailed as err:  # a bad file (iter_points gives its error) or a dead helper
                log.debug("decode helper failed on %s (%s): reading it here", p, err)
                return None
            cloud = self._cloud(rec, h, file_crs)
            del rec
            self.helped += 1
            return cloud
        finally:
            self._free.put(helper)

    def close(self) -> None:
        """Stop the helpers (the early reads' too)."""
        for h in self._all:
            h.close()
        self._all = []
        if self._early is not None:
            self._early.close()


def _all_points(path, crs) -> PointCloud:
    """``PointCloud.concat(list(iter_points(path, crs=crs)))``; an empty file: a cloud of no points."""
    parts = list(iter_points(path, crs=crs))
    if not parts:
        return PointCloud(x=np.zeros(0), y=np.zeros(0), z=np.zeros(0), crs=None)
    return parts[0] if len(parts) == 1 else PointCloud.concat(parts)


class RecordsReader:
    """A store's reader of one file whose records were decoded ahead (a Dask worker's early task,
    :class:`~aerialmap.io.early.DecodedRecords`): :meth:`read` is :meth:`DecodePool.read`, the cloud of
    those records when they match the file's header, else the file read by :func:`iter_points`.
    ``used`` says which it was."""

    def __init__(self, records) -> None:
        self._records = records
        self.used = False

    def read(self, path, *, crs=None) -> PointCloud:
        got, self._records = self._records, None
        if (got is not None and getattr(got, "data", None) is not None
                and not _is_url(path)):
            try:
                cloud = DecodePool.cloud_of_records(_check_path(path), crs, got)
            except Exception as err:  # noqa: BLE001 - the file itself is read below (with its own errors)
                log.debug("records decoded ahead of %s unusable (%s): reading it", path, err)
                cloud = None
            if cloud is not None:
                self.used = True
                return cloud
        return _all_points(path, crs)
