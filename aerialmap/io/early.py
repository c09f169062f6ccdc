"""Early reads: LAZ files decoded by a helper process while the command is still importing its modules.

``aerialmap run`` in this process (the ``sync`` scheduler) spends about a second importing the
classification's modules (numba, scipy, the kernels' caches) on one core before its first point store is
decoded; ``aerialmap classify`` hides the same wait behind its own helper (:func:`~aerialmap.io.pointcloud.
start_read`). :class:`EarlyReads` starts, before those imports, one helper process (``python -S``, lazrs
only, spawned) that decodes the job's LAZ files one after another, each into its own shared memory
(``memfd``, handed over with ``SCM_RIGHTS``), on the core the imports leave free. Once the run knows
which files its stores need (:meth:`EarlyReads.prefer`), the helper starts no other file and the files
decoded that the run does not need are freed; a store that finds its file decoded takes its records
(:meth:`EarlyReads.take`), one that finds it not started reads it itself, one that finds it being decoded
waits for it (one file at most).

This module imports only the standard library (lazrs to locate it), so that starting the helper costs the
command nothing it would not pay anyway. The records are checked against laspy's reading of the header
by their user (:class:`~aerialmap.io.pointcloud.DecodePool`): the cloud is the one
:func:`~aerialmap.io.pointcloud.iter_points` gives, bit for bit, or the file is read in the process.
``AERIALMAP_READ_HELPER=0`` turns the helper off, as the other helpers.
"""

from __future__ import annotations

import logging
import os
import socket
import struct
import subprocess
import sys
import threading

log = logging.getLogger(__name__)

#: ``AERIALMAP_READ_HELPER=0`` turns every decode helper off (the early reads, classify's, the stores' pool)
READ_HELPER_ENV = "AERIALMAP_READ_HELPER"


def lazrs_site() -> str:
    """The folder this process imports lazrs from: a helper started with ``python -S`` (no site
    initialisation, which costs more than its own start) puts it first on its path."""
    import lazrs

    return os.path.dirname(os.path.dirname(os.path.abspath(lazrs.__file__)))


def release_mapping(owner, mem: str = "mem") -> None:
    """Close the shared-memory mapping ``owner.<mem>`` (if any; one a record view still refers to goes with
    the last view) and the file descriptor ``owner.fd`` (if open), and mark both closed."""
    m = getattr(owner, mem, None)
    if m is not None:
        try:
            m.close()
        except BufferError:  # an array still views it: the mapping goes with the last one
            pass
        setattr(owner, mem, None)
    if owner.fd >= 0:
        os.close(owner.fd)
        owner.fd = -1


def selection_bits() -> int:
    """lazrs's selection bits of :data:`SELECTION` (the layers the early decoders decode)."""
    import lazrs

    bits = 0
    for name in SELECTION:
        bits |= getattr(lazrs, "SELECTIVE_DECOMPRESS_" + name)
    return bits


def read_helpers_on() -> bool:
    """The decode helpers are not switched off (:data:`READ_HELPER_ENV`)."""
    return os.environ.get(READ_HELPER_ENV, "1") != "0"


#: decoded records held at most (bytes) ahead of the stores that take them; the helper waits beyond, and a
#: file whose records would pass it is read by the process (a 200 m tile of 500 k points holds 18 MB; the
#: imports leave time for about four; a 1 km tile of 2.5 M points, 90 MB, is decoded alone)
MAX_AHEAD_BYTES = 128 << 20

#: the layers decoded (lazrs selection names), as :func:`aerialmap.io.pointcloud._selection` with classes
SELECTION = ("XY_RETURNS_CHANNEL", "Z", "INTENSITY", "RGB", "CLASSIFICATION")

_REPLY = struct.Struct("<qqq")  # point count (-1: an error follows as text), record size, offset to points

# the helper (``python -S -c``; imports lazrs only): reads one request per packet (a path in hex and the
# bytes of records it may make), decodes the file's records (the LASzip VLR and the point offset from its
# own header) into a new memfd and sends (count, record size, offset) + the VLR with the memfd; an error (a
# file larger than allowed included: it is read in the process) is (-1, 0, 0) + its text
_HELPER_HEAD = r"""
import mmap, os, signal, socket, struct, sys
signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the owner's: it stops this process
sys.path.insert(0, sys.argv.pop(1))
import lazrs
sock = socket.socket(fileno=int(sys.argv[1]))
sel = 0
for name in sys.argv[2].split(","):
    sel |= getattr(lazrs, "SELECTIVE_DECOMPRESS_" + name)
sel = lazrs.DecompressionSelection(sel)
reply = struct.Struct("<qqq")

"""

# where a LAZ file's records start, how many there are and its LASzip VLR, from its header (the
# standard library only): part of the helper's code, and :func:`laz_layout` here
_LAYOUT_CODE = r"""
def layout(f):
    head = f.read(375)
    if len(head) < 227 or head[:4] != b"LASF":
        raise ValueError("not a LAS file")
    header_size, offset, n_vlrs = struct.unpack_from("<HII", head, 94)
    fmt, _rec_len, count = struct.unpack_from("<BHI", head, 104)
    if head[25] >= 4 and len(head) >= 255:
        count = struct.unpack_from("<Q", head, 247)[0] or count
    if not fmt & 0xC0:
        raise ValueError("not compressed")
    f.seek(header_size)
    for _ in range(n_vlrs):
        vh = f.read(54)
        if len(vh) < 54:
            break
        user, (record, length) = vh[2:18].rstrip(b"\0"), struct.unpack_from("<HH", vh, 18)
        body = f.read(length)
        if user == b"laszip encoded" and record == 22204:
            return offset, count, body
    raise ValueError("no LASzip VLR")
"""

_HELPER_LOOP = r"""
while True:
    try:
        req = sock.recv(1 << 16)
    except OSError:
        break
    if not req:
        break  # the owner closed its end
    fd = -1
    try:
        path_hex, budget = req.decode().split()
        path = bytes.fromhex(path_hex).decode("utf-8", "surrogateescape")
        with open(path, "rb") as f:
            offset, count, vlr = layout(f)
            size = lazrs.LazVlr(vlr).item_size()
            if count <= 0 or count * size > os.fstat(f.fileno()).st_size * 1024:
                raise ValueError("no points, or more than the file can hold")
            if count * size > int(budget):
                raise ValueError("larger than the records the owner holds at most")
            fd = os.memfd_create("aerialmap-early")
            os.ftruncate(fd, count * size)
            with mmap.mmap(fd, count * size) as mem, memoryview(mem) as view:
                f.seek(offset)
                lazrs.LasZipDecompressor(f, vlr, sel).decompress_many(view)
        msg, fds = reply.pack(count, size, offset) + vlr, [fd]
    except Exception as err:
        msg, fds = reply.pack(-1, 0, 0) + repr(err).encode()[:2000], []
    try:
        socket.send_fds(sock, [msg], fds) if fds else sock.send(msg)
    except OSError:
        break
    finally:
        if fd >= 0:
            os.close(fd)
"""

_HELPER_CODE = _HELPER_HEAD + _LAYOUT_CODE + _HELPER_LOOP

_layout_ns: dict = {"struct": struct}
exec(_LAYOUT_CODE, _layout_ns)  # noqa: S102 - our own code, shared with the helper's
laz_layout = _layout_ns["layout"]
laz_layout.__doc__ = """``(offset to the points, point count, LASzip VLR)`` of an open LAZ file, from its header;
raises ValueError for a file that is not LAS, not compressed or without a LASzip VLR."""


class DecodedRecords:
    """The decoded point records of one LAZ file in this process's memory (:func:`decode_laz_records`; on a
    Dask worker, the result of an early task): what :class:`EarlyRecords` gives, in a NumPy buffer that
    pickles (a task's result may move between workers)."""

    def __init__(self, data, count: int, size: int, offset: int, vlr: bytes):
        self.data, self.count, self.size, self.offset, self.vlr = data, count, size, offset, vlr

    @property
    def nbytes(self) -> int:
        return self.count * self.size

    def records(self, dtype):
        return self.data.view(dtype)

    def close(self) -> None:
        """Nothing: the worker holding this task result frees it (its user only drops its reference)."""

    def __sizeof__(self) -> int:  # what Dask counts in a worker's memory and weighs when it places a store
        return object.__sizeof__(self) + (0 if self.data is None else int(self.data.nbytes)) + len(self.vlr)


def decode_laz_records(path) -> DecodedRecords | None:
    """Decode a local LAZ file's records (the layers of :data:`SELECTION`) here, as the helper does; None
    when it cannot (the file is then read by its user, who reports its errors). The header is checked
    first (:func:`~aerialmap.io.pointcloud.check_header`): lazrs aborts the process on some corrupt chunk
    tables, and this runs in the process of a Dask worker."""
    try:
        import lazrs
        import numpy as np

        from .pointcloud import check_header

        check_header(path)
        sel = selection_bits()
        with open(path, "rb") as f:
            offset, count, vlr = laz_layout(f)
            size = lazrs.LazVlr(vlr).item_size()
            if count <= 0 or count * size > os.fstat(f.fileno()).st_size * 1024:
                return None
            data = np.empty(count * size, dtype=np.uint8)
            f.seek(offset)
            lazrs.LasZipDecompressor(f, vlr, lazrs.DecompressionSelection(sel)).decompress_many(data)
        return DecodedRecords(data, count, size, offset, bytes(vlr))
    except Exception as err:  # noqa: BLE001 - its user reads the file (and reports what is wrong)
        log.debug("early decode of %s failed: %s", path, err)
        return None


class EarlyRecords:
    """The decoded records of one file (shared memory; :meth:`close` frees it)."""

    def __init__(self, fd: int, count: int, size: int, offset: int, vlr: bytes):
        self.fd, self.count, self.size, self.offset, self.vlr = fd, count, size, offset, vlr
        self._mem = None

    @property
    def nbytes(self) -> int:
        return self.count * self.size

    def records(self, dtype):
        """The records as a NumPy array of ``dtype`` (valid until :meth:`close`)."""
        import mmap

        import numpy as np

        if self._mem is None:
            self._mem = mmap.mmap(self.fd, self.nbytes, prot=mmap.PROT_READ)
        return np.frombuffer(self._mem, dtype=np.uint8, count=self.nbytes).view(dtype)

    def close(self) -> None:
        release_mapping(self, "_mem")


def _key(path) -> str:
    return os.path.realpath(os.fspath(path))


class EarlyReads:
    """A helper process decoding LAZ files ahead of the point stores that need them.

    Parameters
    ----------
    paths : list of path
        The files, in the order they are first expected (:meth:`prefer` changes it).
    helpers : int
        Helper processes (one: the imports hold the other core; each decodes on one core).
    max_ahead : int
        Decoded bytes held at most: the helpers wait for :meth:`take` beyond, and leave a file whose
        records would pass it to the process (a large tile is read there chunk by chunk, as without them).
    """

    def __init__(self, paths, *, helpers: int = 1, max_ahead: int = MAX_AHEAD_BYTES):
        self._pending: list[str] = [_key(p) for p in paths]
        self._busy: set[str] = set()
        self._done: dict[str, EarlyRecords | None] = {}
        self._keep: set[str] | None = None  # the files still wanted (None: all of them)
        self._held = 0
        self._max = max_ahead
        self._cond = threading.Condition()
        self._closed = False
        self._helpers: list[tuple[socket.socket, subprocess.Popen]] = []
        self.decoded = 0  # files decoded by a helper
        self.taken = 0  # of those, files taken by the run
        if not self._pending or not read_helpers_on():
            return
        if not (hasattr(os, "memfd_create") and hasattr(socket, "send_fds") and hasattr(socket, "AF_UNIX")):
            return
        for i in range(helpers):
            try:
                self._start(i)
            except Exception as err:  # noqa: BLE001 - no helper: the files are read in the process
                log.debug("no early decode helper: %s", err)
                break

    def _start(self, i: int) -> None:
        site = lazrs_site()
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            proc = subprocess.Popen([sys.executable, "-S", "-c", _HELPER_CODE, site, str(theirs.fileno()),
                                     ",".join(SELECTION)], pass_fds=(theirs.fileno(),),
                                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        except BaseException:
            mine.close()
            raise
        finally:
            theirs.close()
        self._helpers.append((mine, proc))
        threading.Thread(target=self._serve, args=(mine,), name=f"aerialmap-early-{i}", daemon=True).start()

    @property
    def size(self) -> int:
        """Helpers started (0: every file is read in the process)."""
        return len(self._helpers)

    def _serve(self, sock: socket.socket) -> None:
        """Feed one helper the next file wanted, and keep what it returns, until closed or the helper
        dies (its file is then read in the process)."""
        current = None
        try:
            while True:
                with self._cond:
                    while not self._closed and (not self._pending or self._held >= self._max):
                        self._cond.wait()
                    if self._closed:
                        return
                    current = self._pending.pop(0)
                    self._busy.add(current)
                with self._cond:
                    budget = max(0, self._max - self._held)
                sock.send(f"{os.fsencode(current).hex()} {budget}".encode())
                msg, fds, _flags, _addr = socket.recv_fds(sock, 1 << 16, 1)
                if len(msg) < _REPLY.size:
                    raise EOFError("the helper ended")
                count, size, offset = _REPLY.unpack_from(msg)
                got = EarlyRecords(fds[0], count, size, offset, msg[_REPLY.size:]) if count > 0 and fds else None
                if got is None:
                    for fd in fds:
                        os.close(fd)
                    log.debug("early decode of %s failed: %s", current, msg[_REPLY.size:].decode(errors="replace"))
                with self._cond:
                    self._busy.discard(current)
                    if self._closed or (self._keep is not None and current not in self._keep):
                        if got is not None:
                            got.close()
                    else:
                        self._done[current] = got
                        if got is not None:
                            self._held += got.nbytes
                            self.decoded += 1
                    current = None
                    self._cond.notify_all()
        except (OSError, EOFError, struct.error) as err:
            log.debug("early decode helper stopped: %s", err)
        finally:
            with self._cond:
                if current is not None:
                    self._busy.discard(current)
                    self._done.setdefault(current, None)
                self._cond.notify_all()

    def prefer(self, paths) -> None:
        """The run knows what it needs: ``paths``, the files still wanted. The helper starts no new file
        (its time was the import's; from now on the run's store threads decode on every core, and a file
        they wait for on one helper core would come later); those decoded or being decoded are kept if
        wanted, the others freed."""
        keys = {_key(p) for p in paths}
        with self._cond:
            self._keep = keys
            self._pending = []
            for k in [k for k in self._done if k not in keys]:
                got = self._done.pop(k)
                if got is not None:
                    self._held -= got.nbytes
                    got.close()
            self._cond.notify_all()

    def holds(self, path) -> bool:
        """Whether the records of ``path`` are decoded (or being decoded) and not taken yet."""
        k = _key(path)
        with self._cond:
            return k in self._busy or self._done.get(k) is not None

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Wait until the helpers have nothing left to start or finish (or cannot go on: closed, dead,
        or the records held reached ``max_ahead``); returns whether that happened within ``timeout``."""
        def idle() -> bool:
            alive = any(proc.poll() is None for _sock, proc in self._helpers)
            return (self._closed or not alive or not self._busy
                    and (not self._pending or self._held >= self._max))

        with self._cond:
            return self._cond.wait_for(idle, timeout)

    def take(self, path) -> EarlyRecords | None:
        """The decoded records of ``path`` (the caller closes them), waiting while a helper decodes it;
        None when it was not started (it is then struck off the list), failed or is not on the list."""
        k = _key(path)
        with self._cond:
            if k in self._pending:
                self._pending.remove(k)
                return None
            while k in self._busy:
                self._cond.wait()
            got = self._done.pop(k, None)
            if got is not None:
                self._held -= got.nbytes
                self.taken += 1
                self._cond.notify_all()
            return got

    def close(self) -> None:
        """Stop the helpers and free every record not taken."""
        with self._cond:
            if self._helpers and not self._closed:
                log.debug("early reads: %d files decoded, %d taken", self.decoded, self.taken)
            self._closed = True
            self._pending = []
            done, self._done, self._held = self._done, {}, 0
            self._cond.notify_all()
        for got in done.values():
            if got is not None:
                got.close()
        for sock, proc in self._helpers:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()
            if proc.poll() is None:
                proc.kill()
            proc.wait()
        self._helpers = []

    def __enter__(self) -> EarlyReads:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
