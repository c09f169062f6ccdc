"""Remote tiles (aerialmap.io.remote, and COPC over HTTP in aerialmap.io.copc) against real HTTP servers on
127.0.0.1: one that honours Range requests (written here: single ranges, If-Range, ETag, and faults on
demand: a body cut short, a stall, an error status) and Python's http.server, which ignores Range.

Truth: the served files' own bytes and SHA-256, and the local reads of the same files.
"""

from __future__ import annotations

import functools
import hashlib
import http.server
import re
import socket
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from aerialmap.errors import PointCloudError
from aerialmap.io import copc, pointcloud, remote
from aerialmap.io.pointcloud import write_las
from aerialmap.synth.aerial import config_for_points, make_survey

FIELDS = ("x", "y", "z", "intensity", "rgb", "return_number", "number_of_returns", "classification")


class RangeHandler(http.server.BaseHTTPRequestHandler):
    """Serves ``server.root`` with single byte ranges, ETag (content hash) and If-Range; HTTP/1.1 keep-alive.

    Faults, set on the server: ``cut_after`` (send only that many body bytes of a full answer, then close;
    of partial answers too with ``cut_partial``), ``stall`` (seconds to sleep before answering), ``status``
    (answer every GET with it), ``fail_first`` ((n, status): answer the next n GETs with status).
    """

    protocol_version = "HTTP/1.1"

    def log_message(self, *args):  # quiet
        pass

    def do_GET(self):  # noqa: N802 - http.server API
        srv = self.server
        srv.log.append((self.path, self.headers.get("Range"), self.headers.get("If-Range")))
        srv.ports.add(self.client_address[1])
        if srv.stall:
            time.sleep(srv.stall)
        status = srv.status
        if srv.fail_first and srv.fail_first[0] > 0:
            srv.fail_first = (srv.fail_first[0] - 1, srv.fail_first[1])
            status = srv.fail_first[1]
        if status:
            self.send_response(status)
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        f = srv.root / self.path.lstrip("/").split("?")[0]
        if not f.is_file():
            self.send_response(404)
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        data = f.read_bytes()
        etag = '"' + hashlib.md5(data).hexdigest() + '"'
        rng = self.headers.get("Range")
        if_range = self.headers.get("If-Range")
        start, end, partial = 0, len(data) - 1, False
        if rng and (if_range is None or if_range == etag):
            m = re.fullmatch(r"bytes=(\d+)-(\d*)", rng)
            start = int(m.group(1))
            end = min(int(m.group(2)), len(data) - 1) if m.group(2) else len(data) - 1
            if start >= len(data):
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{len(data)}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            partial = True
        body = data[start:end + 1]
        self.send_response(206 if partial else 200)
        self.send_header("ETag", etag)
        self.send_header("Accept-Ranges", "bytes")
        self.send_header("Content-Length", str(len(body)))
        if partial:
            self.send_header("Content-Range", f"bytes {start}-{end}/{len(data)}")
        self.end_headers()
        if srv.cut_after is not None and not partial or (srv.cut_after is not None and srv.cut_partial):
            self.wfile.write(body[: srv.cut_after])
            self.wfile.flush()
            self.close_connection = True
            self.connection.shutdown(socket.SHUT_RDWR)
            return
        with srv.count_lock:  # counted before the write: the client may have read it all before this thread runs on
            srv.bytes_sent += len(body)
        self.wfile.write(body)


def _serve(handler, root: Path, **faults):
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    srv.daemon_threads = True
    srv.handle_error = lambda request, address: None  # a client closing mid-body (by design here) is not news
    srv.root = root
    srv.log = []
    srv.ports = set()
    srv.bytes_sent = 0
    srv.count_lock = threading.Lock()
    srv.stall = 0.0
    srv.status = None
    srv.cut_after = None
    srv.cut_partial = False
    srv.fail_first = None
    for k, v in faults.items():
        setattr(srv, k, v)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    return srv


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A COPC tile, a plain LAZ of the same points and a binary blob, in one served folder."""
    root = tmp_path_factory.mktemp("www")
    s = make_survey(config_for_points(40_000, crs="EPSG:2154", origin=(700_000.0, 6_600_000.0)))
    copc.write_copc(root / "tile.copc.laz", s.cloud, scale=0.001, max_node_points=1500)
    write_las(root / "tile.laz", s.cloud, point_format=7)
    (root / "blob.bin").write_bytes(np.random.default_rng(0).integers(0, 256, 300_000, dtype=np.uint8).tobytes())
    return root


@pytest.fixture(autouse=True)
def quick_retries(monkeypatch):
    monkeypatch.setattr(remote, "BACKOFF", 0.01)


@pytest.fixture
def ranged(files):
    srv = _serve(RangeHandler, files)
    yield srv, f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


@pytest.fixture
def plain(files):
    """Python's own file server: no Range support (always 200 with the whole file)."""
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(files))
    handler.log_message = lambda *a: None
    srv = _serve(handler, files)
    yield srv, f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def assert_same(a, b):
    assert len(a) == len(b)
    for f in FIELDS:
        va, vb = getattr(a, f), getattr(b, f)
        assert (va is None) == (vb is None), f
        if va is not None:
            np.testing.assert_array_equal(va, vb, err_msg=f)
    assert pointcloud.crs_equal(a.crs, b.crs)


# ---------------------------------------------------------------------------------------------- names
def test_urls_and_their_names():
    assert remote.is_url("https://bucket.s3.amazonaws.com/t/a.copc.laz")
    assert remote.is_url("HTTP://h/a.laz")
    assert not remote.is_url(Path("http:/h/a.laz")) and not remote.is_url("/data/a.laz")
    assert not remote.is_url("s3://bucket/a.laz")
    # the point reader's own test (it does not import the remote readers) says the same of every source
    for src in ("https://bucket.s3.amazonaws.com/t/a.copc.laz", "HTTP://h/a.laz", "HtTpS://h", "http:/h/a.laz",
                Path("http:/h/a.laz"), "/data/a.laz", "s3://bucket/a.laz", "", "https:", b"http://h/a.laz"):
        assert pointcloud._is_url(src) == remote.is_url(src), src
    u = "https://h.example/x/LHD_FXX_0770_6278%20v2.copc.laz?X-Amz-Signature=abc"
    assert remote.url_path(u).name == "LHD_FXX_0770_6278 v2.copc.laz"
    assert remote.url_path(u).stem == "LHD_FXX_0770_6278 v2.copc" and remote.url_path(u).parent.name == "x"
    assert "abc" not in remote.display(u)
    # a renewed presigned signature finds the same cached copy
    assert remote.cache_path(u, "/c") == remote.cache_path(u.replace("abc", "def"), "/c")
    assert remote.cache_path(u, "/c") != remote.cache_path(u.replace("/x/", "/y/"), "/c")


# ---------------------------------------------------------------------------------------------- ranges
def test_range_source_reads_any_slice(ranged, files):
    srv, base = ranged
    data = (files / "blob.bin").read_bytes()
    with remote.RangeSource(f"{base}/blob.bin", read_ahead=1000) as s:
        assert s.size == len(data)
        for pos, n in [(0, 10), (12345, 70_000), (len(data) - 5, 50), (500, 1), (299_990, 10)]:
            s.seek(pos)
            assert s.read(n) == data[pos:pos + n]
            assert s.tell() == min(pos + n, len(data))
        s.seek(-7, 2)
        assert s.read() == data[-7:]
        assert s.read(10) == b""
        fetched = s.bytes_fetched
    assert fetched < len(data) // 2  # only the slices asked for (and their read-ahead)
    assert all(r is not None for _, r, _ in srv.log)  # every request was a range request


def test_prefetched_ranges_are_fetched_in_parallel_and_served_once(ranged, files):
    srv, base = ranged
    data = (files / "blob.bin").read_bytes()
    ranges = [(1000, 5000), (40_000, 20_000), (100_000, 1), (200_000, 99_000), (299_999, 1)]
    with remote.RangeSource(f"{base}/blob.bin") as s:
        s.seek(0)
        s.read(10)  # the size and ETag first, as laspy reads the header first
        srv.ports.clear()
        s.prefetch(ranges, connections=3)
        assert len(srv.ports) >= 2  # several connections
        n = len(srv.log)
        for o, k in reversed(ranges):
            s.seek(o)
            buf = bytearray(k)
            assert s.readinto(buf) == k and bytes(buf) == data[o:o + k]
        assert len(srv.log) == n  # all served from memory
        s.seek(40_000)
        buf = bytearray(20_000)
        s.readinto(buf)  # served once only: this one is fetched again
        assert len(srv.log) == n + 1 and bytes(buf) == data[40_000:60_000]
        assert s.requests == len(srv.log) and s.bytes_fetched == srv.bytes_sent


def test_remote_copc_reads_its_nodes_over_several_connections(ranged, files, monkeypatch):
    srv, base = ranged
    box = (700_000.0, 6_600_000.0, 700_030.0, 6_600_030.0)
    monkeypatch.setenv("AERIALMAP_HTTP_CONNECTIONS", "4")
    got = copc.read_points(f"{base}/tile.copc.laz", bbox=box)
    assert len(srv.ports) >= 2
    assert_same(got, pointcloud.read_points(files / "tile.copc.laz", bbox=box))
    monkeypatch.setenv("AERIALMAP_HTTP_CONNECTIONS", "1")
    srv.ports.clear()
    assert_same(copc.read_points(f"{base}/tile.copc.laz", bbox=box), got)
    assert len(srv.ports) == 1


def test_range_source_on_a_server_ignoring_range(plain):
    _srv, base = plain
    with remote.RangeSource(f"{base}/blob.bin") as s, pytest.raises(remote.RangeNotSupported,
                                                                     match="ignores HTTP Range"):
        s.read(10)


# ---------------------------------------------------------------------------------------------- COPC
def test_remote_copc_box_read_by_range_requests(ranged, files):
    srv, base = ranged
    box = (700_005.0, 6_600_005.0, 700_020.0, 6_600_040.0)
    st_ = copc.ReadStats()
    got = copc.read_points(f"{base}/tile.copc.laz", bbox=box, stats=st_)
    assert_same(got, pointcloud.read_points(files / "tile.copc.laz", bbox=box))
    size = (files / "tile.copc.laz").stat().st_size
    assert st_.bytes_read == srv.bytes_sent
    assert 0 < st_.bytes_read < 0.7 * size, (st_.bytes_read, size)
    assert all(r is not None for _, r, _ in srv.log)


def test_remote_copc_is_recognised_and_its_header_read_alone(ranged, files):
    srv, base = ranged
    assert copc.is_copc(f"{base}/tile.copc.laz")
    assert not copc.is_copc(f"{base}/tile.laz")
    info = copc.read_info(f"{base}/tile.copc.laz")
    local = pointcloud.read_info(files / "tile.copc.laz")
    assert (info.count, info.bounds, info.point_format) == (local.count, local.bounds, local.point_format)
    assert pointcloud.crs_equal(info.crs, local.crs)
    info = copc.read_info(f"{base}/tile.laz")  # a plain LAZ's header by range requests too: no download
    assert info.count == pointcloud.read_info(files / "tile.laz").count
    assert srv.bytes_sent < (files / "tile.laz").stat().st_size / 2


def test_remote_copc_on_a_server_ignoring_range_is_downloaded_once(plain, files, tmp_path, monkeypatch):
    monkeypatch.setenv("AERIALMAP_CACHE", str(tmp_path / "cache"))
    _srv, base = plain
    box = (700_005.0, 6_600_005.0, 700_020.0, 6_600_040.0)
    got = copc.read_points(f"{base}/tile.copc.laz", bbox=box)
    assert_same(got, pointcloud.read_points(files / "tile.copc.laz", bbox=box))
    cached = remote.cache_path(f"{base}/tile.copc.laz")
    assert cached.read_bytes() == (files / "tile.copc.laz").read_bytes()


def test_remote_plain_laz_is_fetched_then_read_locally(ranged, files, tmp_path, monkeypatch):
    monkeypatch.setenv("AERIALMAP_CACHE", str(tmp_path / "cache"))
    _srv, base = ranged
    box = (700_005.0, 6_600_005.0, 700_020.0, 6_600_040.0)
    got = copc.read_points(f"{base}/tile.laz", bbox=box)
    assert_same(got, pointcloud.read_points(files / "tile.laz", bbox=box))
    assert remote.cache_path(f"{base}/tile.laz").is_file()


# ---------------------------------------------------------------------------------------------- fetch
def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_fetch_downloads_once_with_checksum(ranged, files, tmp_path):
    srv, base = ranged
    p = remote.fetch(f"{base}/blob.bin", tmp_path)
    assert p.read_bytes() == (files / "blob.bin").read_bytes()
    assert p.with_name("blob.bin.sha256").read_text().split()[0] == _sha(files / "blob.bin")
    sent = srv.bytes_sent
    assert remote.fetch(f"{base}/blob.bin", tmp_path) == p  # cached: revalidated, not downloaded again
    assert srv.bytes_sent - sent <= 1
    assert sorted(q.name for q in p.parent.iterdir()) == ["blob.bin", "blob.bin.json", "blob.bin.lock",
                                                          "blob.bin.sha256"]


def test_fetch_downloads_again_when_the_server_file_changed(ranged, files, tmp_path):
    srv, base = ranged
    (files / "changing.bin").write_bytes(b"a" * 5000)
    p = remote.fetch(f"{base}/changing.bin", tmp_path)
    (files / "changing.bin").write_bytes(b"b" * 5000)  # same length, new ETag
    assert remote.fetch(f"{base}/changing.bin", tmp_path).read_bytes() == b"b" * 5000
    assert p.with_name("changing.bin.sha256").read_text().split()[0] == hashlib.sha256(b"b" * 5000).hexdigest()


def test_fetch_from_a_server_ignoring_range(plain, files, tmp_path):
    _srv, base = plain
    p = remote.fetch(f"{base}/blob.bin", tmp_path)
    assert _sha(p) == _sha(files / "blob.bin")


def test_a_download_cut_once_is_resumed_by_the_next_attempt(ranged, files, tmp_path):
    srv, base = ranged
    srv.cut_after = 100_000  # full answers are cut, range answers are not: the retry resumes
    p = remote.fetch(f"{base}/blob.bin", tmp_path)
    assert _sha(p) == _sha(files / "blob.bin")
    assert srv.log[-1][1] == "bytes=100000-" and srv.log[-1][2] is not None  # resumed, guarded by If-Range


def test_truncated_download_fails_leaves_only_a_part_then_resumes(ranged, files, tmp_path):
    srv, base = ranged
    url = f"{base}/blob.bin"
    srv.cut_after, srv.cut_partial = 50_000, True  # every answer cut: each attempt adds 50 000 bytes
    with pytest.raises(remote.RemoteError) as e:
        remote.fetch(url, tmp_path)
    msg = str(e.value)
    assert "\n" not in msg and ("truncated" in msg or "closed early" in msg) and "3 attempts" in msg, msg
    final = remote.cache_path(url, tmp_path)
    assert not final.exists() and not final.with_name("blob.bin.sha256").exists()
    part = remote.part_path(final)
    assert part.stat().st_size == 3 * 50_000
    srv.cut_after = None
    srv.log.clear()
    p = remote.fetch(url, tmp_path)
    assert _sha(p) == _sha(files / "blob.bin")
    assert ("/blob.bin", "bytes=150000-", srv.log[-1][2]) == srv.log[-1]  # resumed, guarded by If-Range
    assert srv.log[-1][2] is not None
    assert not part.exists()


def test_transient_server_errors_are_tried_again(ranged, files, tmp_path):
    srv, base = ranged
    srv.fail_first = (2, 503)
    assert _sha(remote.fetch(f"{base}/blob.bin", tmp_path)) == _sha(files / "blob.bin")
    srv.fail_first = (2, 502)
    box = (700_005.0, 6_600_005.0, 700_020.0, 6_600_040.0)
    assert_same(copc.read_points(f"{base}/tile.copc.laz", bbox=box),
                pointcloud.read_points(files / "tile.copc.laz", bbox=box))
    srv.fail_first = (3, 503)
    with pytest.raises(remote.RemoteError, match=r"HTTP 503 .*\(3 attempts\)"):
        remote.head(f"{base}/blob.bin")
    srv.fail_first = (1, 404)  # not transient: no second attempt
    with pytest.raises(remote.RemoteError, match="HTTP 404"):
        remote.head(f"{base}/blob.bin")
    assert srv.fail_first == (0, 404)


def test_resume_on_a_server_ignoring_range_starts_again(plain, files, tmp_path):
    _srv, base = plain
    url = f"{base}/blob.bin"
    final = remote.cache_path(url, tmp_path)
    final.parent.mkdir(parents=True)
    remote.part_path(final).write_bytes(b"junk" * 100)  # a stale partial of unknown origin
    p = remote.fetch(url, tmp_path)
    assert _sha(p) == _sha(files / "blob.bin")


def test_a_cut_range_read_is_a_one_line_error(ranged):
    srv, base = ranged
    srv.cut_after, srv.cut_partial = 10, True
    with remote.RangeSource(f"{base}/blob.bin") as s, pytest.raises(remote.RemoteError, match="closed early"):
        s.read(5000)


def test_timeout_is_a_one_line_error_and_leaves_nothing(ranged, tmp_path):
    srv, base = ranged
    srv.stall = 1.5
    t0 = time.perf_counter()
    with pytest.raises(remote.RemoteError, match="timeout") as e:
        remote.fetch(f"{base}/blob.bin", tmp_path, timeout=0.3)
    assert time.perf_counter() - t0 < 1.4
    assert "\n" not in str(e.value)
    final = remote.cache_path(f"{base}/blob.bin", tmp_path)
    assert not final.exists() and not remote.part_path(final).exists()


@pytest.mark.parametrize("status, words", [(404, "no such file"), (403, "presigned"), (500, "run again later")])
def test_http_errors_are_one_line(ranged, tmp_path, status, words):
    srv, base = ranged
    srv.status = status
    with pytest.raises(remote.RemoteError) as e:
        remote.fetch(f"{base}/blob.bin?X-Amz-Signature=secret", tmp_path)
    msg = str(e.value)
    assert f"HTTP {status}" in msg and words in msg and "\n" not in msg and "secret" not in msg
    assert isinstance(e.value, PointCloudError)  # the batch reports the tile and goes on
    final = remote.cache_path(f"{base}/blob.bin", tmp_path)
    assert not final.exists() and not remote.part_path(final).exists()


def test_missing_file_and_refused_connection(ranged, tmp_path):
    _srv, base = ranged
    with pytest.raises(remote.RemoteError, match="HTTP 404"):
        copc.read_points(f"{base}/nope.copc.laz", bbox=(0, 0, 1, 1))
    url = f"http://127.0.0.1:{_free_port()}/a.laz"
    with pytest.raises(remote.RemoteError, match="connection refused"):
        copc.read_info(url)
    with pytest.raises(remote.RemoteError, match="connection refused"):
        remote.fetch(url, tmp_path)


def test_checksum_mismatch_deletes_the_download(ranged, tmp_path):
    _srv, base = ranged
    with pytest.raises(remote.RemoteError, match="SHA-256"):
        remote.fetch(f"{base}/blob.bin", tmp_path, sha256="0" * 64)
    final = remote.cache_path(f"{base}/blob.bin", tmp_path)
    assert not final.exists() and not remote.part_path(final).exists()


def test_expected_checksum_accepted(ranged, files, tmp_path):
    _srv, base = ranged
    p = remote.fetch(f"{base}/blob.bin", tmp_path, sha256=_sha(files / "blob.bin").upper())
    assert p.is_file()


def test_cached_copy_is_used_when_the_server_is_gone(files, tmp_path):
    srv = _serve(RangeHandler, files)
    url = f"http://127.0.0.1:{srv.server_address[1]}/blob.bin"
    p = remote.fetch(url, tmp_path)
    srv.shutdown()
    srv.server_close()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        assert remote.fetch(url, tmp_path) == p
    assert any("using the cached copy" in str(x.message) for x in w)


def test_a_corrupted_cached_copy_is_downloaded_again(ranged, files, tmp_path):
    _srv, base = ranged
    p = remote.fetch(f"{base}/blob.bin", tmp_path)
    p.write_bytes(b"x" * 10)  # size and mtime no longer those recorded beside it
    assert _sha(remote.fetch(f"{base}/blob.bin", tmp_path)) == _sha(files / "blob.bin")


def test_fingerprint_follows_the_content(ranged, files):
    _srv, base = ranged
    (files / "fp.bin").write_bytes(b"1" * 100)
    a = remote.fingerprint(f"{base}/fp.bin")
    assert remote.fingerprint(f"{base}/fp.bin") == a
    (files / "fp.bin").write_bytes(b"2" * 100)
    assert remote.fingerprint(f"{base}/fp.bin") != a


def test_remote_source_answers_the_path_questions_and_reads(ranged, files):
    import pickle

    _srv, base = ranged
    src = remote.as_source(f"{base}/survey/tile.copc.laz")
    assert isinstance(src, str) and remote.is_url(src)
    assert (src.name, src.stem, src.suffix, src.parent.name) == ("tile.copc.laz", "tile.copc", ".laz", "survey")
    assert src.resolve() == src and pickle.loads(pickle.dumps(src)) == src
    assert remote.as_source("/data/a.laz") == Path("/data/a.laz")
    assert remote.as_source(src) is src
    box = (700_005.0, 6_600_005.0, 700_020.0, 6_600_040.0)
    url = remote.as_source(f"{base}/tile.copc.laz")
    assert_same(copc.read_points(url, bbox=box), pointcloud.read_points(files / "tile.copc.laz", bbox=box))


def test_timeout_from_the_environment(ranged, tmp_path, monkeypatch):
    srv, base = ranged
    srv.stall = 1.5
    monkeypatch.setenv("AERIALMAP_HTTP_TIMEOUT", "0.3")
    with pytest.raises(remote.RemoteError, match=r"within 0.3 s \(timeout\)"):
        remote.fetch(f"{base}/blob.bin", tmp_path)


# ---------------------------------------------------------------------------------------------- integration
# These two need the few lines that hand URLs and local COPC box reads from aerialmap.io.pointcloud and the
# batch (config.find_tiles, tiles.build_index / file_fingerprint, runner.run_job) to io.copc / io.remote /
# io.stac (issue 21's integration patch). Strict: once the patch is in, they pass and the marker must go.
PENDING = "needs the issue 21 integration patch in io/pointcloud.py and batch/ (delete this marker then)"


def _rchar() -> int:
    for line in Path("/proc/self/io").read_text().splitlines():
        if line.startswith("rchar:"):
            return int(line.split()[1])
    raise AssertionError("no rchar")


def test_pointcloud_reads_urls_and_local_copc_boxes_through_copc(ranged, files):
    _srv, base = ranged
    box = (700_005.0, 6_600_005.0, 700_020.0, 6_600_040.0)
    local = files / "tile.copc.laz"
    want = copc.read_points(local, bbox=box)
    assert_same(pointcloud.read_points(f"{base}/tile.copc.laz", bbox=box), want)
    assert_same(pointcloud.PointCloud.concat(list(pointcloud.iter_points(f"{base}/tile.copc.laz", bbox=box))),
                want)
    assert pointcloud.read_info(f"{base}/tile.copc.laz").count == pointcloud.read_info(local).count
    thin = (700_000.0, 6_600_000.0, 700_002.0, 6_600_050.0)
    r0 = _rchar()
    got = pointcloud.read_points(local, bbox=thin)
    assert _rchar() - r0 < 0.6 * local.stat().st_size  # the nodes of the strip only, not the whole file
    assert_same(got, copc.read_points(local, bbox=thin))


def test_batch_job_over_urls_equals_the_local_job_and_writes_its_catalog(tmp_path, monkeypatch):
    import pystac

    from aerialmap.batch.config import JobConfig
    from aerialmap.batch.runner import run_job
    from aerialmap.io import raster
    from aerialmap.synth.aerial import make_tiles

    monkeypatch.setenv("AERIALMAP_CACHE", str(tmp_path / "cache"))
    www = tmp_path / "www"
    www.mkdir()
    tiles = make_tiles(config_for_points(40_000, crs="EPSG:2154", origin=(700_000.0, 6_600_000.0)), 2, 1)
    copc.write_copc(www / "a.copc.laz", tiles[0].cloud, scale=0.001, max_node_points=2000)
    write_las(www / "b.laz", tiles[1].cloud, point_format=7)  # a plain LAZ tile: downloaded into the cache
    srv = _serve(RangeHandler, www)
    base = f"http://127.0.0.1:{srv.server_address[1]}"

    def job(tl, out):
        cfg = JobConfig.model_validate({"tiles": tl, "train": {"classes_from_file": True}, "vehicle": "ugv",
                                        "output": {"dir": str(tmp_path / out)}})
        r = run_job(cfg, scheduler="sync")
        assert r.ok, [t.error for t in r.tiles]
        return raster.read_class_raster(tmp_path / out / "classes.tif")[0], r

    try:
        got, rep = job([f"{base}/a.copc.laz", f"{base}/b.laz"], "remote")
        want, _ = job([str(www / "a.copc.laz"), str(www / "b.laz")], "local")
        np.testing.assert_array_equal(got, want)
        assert sorted(t.path for t in rep.tiles) == [f"{base}/a.copc.laz", f"{base}/b.laz"]
        assert remote.cache_path(f"{base}/b.laz").is_file() and not remote.cache_path(f"{base}/a.copc.laz").exists()
        _again, rep2 = job([f"{base}/a.copc.laz", f"{base}/b.laz"], "remote")  # unchanged on the server
        assert {t.status for t in rep2.tiles} == {"skipped"}
        cat = pystac.Catalog.from_file(str(tmp_path / "remote" / "catalog.json"))
        items = {it.properties["aerialmap:product"]: it for it in cat.get_items(recursive=True)}
        assert {"classes", "cost"} <= set(items)
        assert items["cost"].properties["aerialmap:vehicle"] == "ugv"
    finally:
        srv.shutdown()
        srv.server_close()


def test_classify_command_takes_urls_and_matches_the_local_run(ranged, files, tmp_path, monkeypatch, capsys):
    """``aerialmap classify URL`` (a COPC by range requests) writes the class raster of the local file."""
    from typer.testing import CliRunner

    from aerialmap.cli import app, main
    from aerialmap.io import raster

    _srv, base = ranged
    monkeypatch.setenv("AERIALMAP_CACHE", str(tmp_path / "cache"))
    runner = CliRunner()
    for src, out in ((f"{base}/tile.copc.laz", "remote"), (str(files / "tile.copc.laz"), "local")):
        r = runner.invoke(app, ["classify", src, "--classes-from-file", "--no-probabilities", "--no-geometry",
                                "--out", str(tmp_path / out), "--quiet"])
        assert r.exit_code == 0, r.output
    got, ggrid, _, _ = raster.read_class_raster(tmp_path / "remote" / "classes.tif")
    want, wgrid, _, _ = raster.read_class_raster(tmp_path / "local" / "classes.tif")
    assert ggrid == wgrid
    np.testing.assert_array_equal(got, want)
    assert (got >= 0).sum() > 1000
    code = main(["classify", f"{base}/missing.laz", "--classes-from-file", "--out", str(tmp_path / "missing"),
                 "--quiet"])
    err = capsys.readouterr().err
    assert code != 0 and "Traceback" not in err and "missing.laz: HTTP 404" in err
    assert not (tmp_path / "missing" / "classes.tif").exists()
