"""Early reads on a Dask cluster: the workers decode a job's LAZ tiles while the client still imports.

``aerialmap run --scheduler tcp://...`` spends about 2 s before its first task reaches the cluster (the
imports of the job's configuration, the pipeline's modules and numba with it, then ``distributed``); the
workers meanwhile idle. :class:`ClusterEarlyReads` connects to the scheduler first (``distributed`` and this
module only: no numba) and submits one task per LAZ tile that decodes its point records on a worker
(:func:`aerialmap.io.early.decode_laz_records`, the result held in that worker's memory). When the run
submits a tile's point store it passes that task as the store's argument: Dask runs the store where the
records are, and the store fills its cloud from them when they match the file's header
(:class:`aerialmap.io.pointcloud.RecordsReader`; else it reads the file, with the file's errors). The
records are freed once their store ran, or when the run does not need them (:meth:`prefer`) or ends.

At most :data:`MAX_AHEAD_BYTES` times the workers of records are asked for ahead (by the headers' point
counts), no tile of more than that.
Only for a first run (or ``--force``) of local tiles; ``AERIALMAP_READ_HELPER=0`` turns it off, as the
other early reads. A scheduler that cannot be reached here is left to the run, which reports it.
"""

from __future__ import annotations

import logging
import uuid

from ..io.early import _key, decode_laz_records, laz_layout, read_helpers_on

log = logging.getLogger(__name__)

#: decoded records asked for ahead, per worker (bytes; as the in-process early reads): a 200 m tile of 500 k
#: points holds 18 MB
MAX_AHEAD_BYTES = 128 << 20


def _record_bytes(path) -> int:
    """The bytes of a LAZ file's decoded records, as a worker allocates them (0 when unreadable)."""
    try:
        import lazrs

        with open(path, "rb") as f:
            _offset, count, vlr = laz_layout(f)
        return int(count) * int(lazrs.LazVlr(vlr).item_size())
    except Exception:  # noqa: BLE001 - not decoded early: its store reads (and reports) it
        return 0


class ClusterEarlyReads:
    """LAZ files decoded on a Dask cluster's workers ahead of the point stores of a run.

    Parameters
    ----------
    address : str
        The scheduler's address.
    paths : list of path
        The job's LAZ tiles.
    timeout : str
        How long to try the scheduler (the run then tries again and reports what fails).
    """

    def __init__(self, address: str, paths, *, timeout: str = "3s", max_ahead: int = MAX_AHEAD_BYTES):
        self.address = address
        self.client = None
        self.used = 0  # stores that took their records
        self._futures: dict = {}
        if not paths or not read_helpers_on():
            return
        try:
            from distributed import Client

            self.client = Client(address, timeout=timeout)
            workers = max(1, len(self.client.scheduler_info().get("workers", {})))
        except Exception as err:  # noqa: BLE001 - the run connects again and says what is wrong
            log.debug("no early reads on %s: %s", address, err)
            self.close()
            return
        run = uuid.uuid4().hex[:8]
        budget = max_ahead * workers
        sizes = [(p, _record_bytes(p)) for p in paths]
        # the largest first, as the stores run (and their ground blocks want them)
        for p, n in sorted(sizes, key=lambda item: -item[1]):
            if n <= 0 or n > budget or n > max_ahead:  # a tile of more records is read by its store
                continue
            budget -= n
            self._futures[_key(p)] = self.client.submit(decode_laz_records, str(p), pure=False,
                                                        key=f"early-{run}-{len(self._futures)}",
                                                        priority=4 * 2**40 + n)

    def __enter__(self) -> ClusterEarlyReads:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def connected(self) -> bool:
        """Still connected to the scheduler (the run may start minutes later, after training)."""
        return self.client is not None and getattr(self.client, "status", None) == "running"

    def prefer(self, paths) -> None:
        """The run's stores need ``paths``: the records of other files are freed."""
        keep = {_key(p) for p in paths}
        for k in [k for k in self._futures if k not in keep]:
            self._futures.pop(k).release()

    def take(self, path):
        """The task decoding ``path`` (a future to pass to its store), or None; the run holds it from here."""
        return self._futures.pop(_key(path), None)

    def close(self) -> None:
        """Free what no store took and close the connection."""
        for f in self._futures.values():
            f.release()
        self._futures = {}
        if self.client is not None:
            client, self.client = self.client, None
            try:
                client.close()
            except Exception:  # noqa: BLE001 - closing a connection to a scheduler that went away
                log.debug("closing the early reads' client failed", exc_info=True)
