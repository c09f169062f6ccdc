"""EarlyReads: a helper process decodes a job's LAZ files while ``aerialmap run`` imports its modules; the
point stores then take the records. The cloud must be the one iter_points gives, bit for bit, with its
errors; files the run does not need are freed; a file not started is read in the process; the helper
never changes what a run writes."""

import os
import signal

import yaml
from conftest import (
    assert_errors_of_iter_points,
    assert_same_cloud,
    bad_laz_copies,
    interrupt_script,
    iter_points_cloud,
    random_las,
)

from aerialmap.batch.jobfile import early_job, early_laz, is_address
from aerialmap.io.early import SELECTION, EarlyReads, decode_laz_records
from aerialmap.io.pointcloud import DecodePool, RecordsReader, _lazrs_bits, _selection


def early_tiles(job, *, on: str = "sync", **kw) -> list:
    """The tiles ``aerialmap run JOB`` decodes before it loads the job (commands/run.py, from
    :func:`early_job`): ``on="sync"``, in this process; ``"cluster"``, on the workers of the scheduler at an
    address."""
    target, tiles = early_job(job, **kw)
    return tiles if target is not None and is_address(target) == (on == "cluster") else []


def job_scheduler(job, scheduler=None):
    return early_job(job, scheduler=scheduler)[0]


def _write(path, fmt=7, n=30_000, seed=0):
    return random_las(path, fmt=fmt, n=n, seed=seed, scan_flags=False)


def test_selection_is_the_one_the_process_reads():
    import lazrs

    bits = 0
    for name in SELECTION:
        bits |= getattr(lazrs, f"SELECTIVE_DECOMPRESS_{name}")
    assert bits == _lazrs_bits(_selection(True))


def test_early_records_give_the_clouds_of_iter_points(tmp_path):
    # formats 3 (LAS 1.2), 7 and 8 (LAS 1.4), files of one and of several LAZ chunks (50 k points each)
    files = [_write(tmp_path / f"f{i}.laz", fmt=fmt, n=n, seed=i)
             for i, (fmt, n) in enumerate([(3, 5_000), (7, 120_000), (8, 90_000), (7, 70_000)])]
    with EarlyReads(files) as early:
        assert early.size == 1  # memfd, SCM_RIGHTS and the lazrs wheel are there on Linux
        assert early.wait_idle(60)
        assert early.decoded == len(files)
        pool = DecodePool(0, early=early)
        for p in files:
            assert_same_cloud(pool.read(p), iter_points_cloud(p))
        assert pool.helped == early.taken == len(files)
        assert early._held == 0  # every record taken was freed
        # taken once: a second read is the process's own, the same cloud
        assert_same_cloud(pool.read(files[1], crs="EPSG:2154"), iter_points_cloud(files[1], crs="EPSG:2154"))
        assert pool.helped == len(files)


def test_prefer_frees_what_the_run_does_not_need_and_starts_nothing_new(tmp_path):
    files = [_write(tmp_path / f"f{i}.laz", n=20_000, seed=i) for i in range(4)]
    # room for two files' records ahead (36-byte records of format 7): the helper decodes two, then waits
    with EarlyReads(files, max_ahead=2 * 20_000 * 36) as early:
        assert early.wait_idle(60)
        assert early.decoded == 2 and len(early._done) == 2
        early.prefer([files[1], files[3]])  # files[0] is not needed, files[3] not decoded yet
        assert list(early._done) == [os.path.realpath(files[1])] and early._pending == []
        assert early.take(files[0]) is None and early.take(files[3]) is None and early.take(files[2]) is None
        got = early.take(files[1])
        assert got is not None and got.count == 20_000
        got.close()
        assert early._held == 0 and early.decoded == 2


def test_a_file_not_started_is_read_in_the_process(tmp_path):
    files = [_write(tmp_path / f"f{i}.laz", n=10_000, seed=i) for i in range(3)]
    with EarlyReads(files, max_ahead=10_000 * 36) as early:  # one file, then the helper waits
        assert early.wait_idle(60)
        pool = DecodePool(0, early=early)
        assert_same_cloud(pool.read(files[2]), iter_points_cloud(files[2]))  # struck off the list, read here
        assert pool.helped == 0
        assert_same_cloud(pool.read(files[0]), iter_points_cloud(files[0]))
        assert pool.helped == 1
        assert early.wait_idle(60) and early.decoded == 2  # files[1], once there was room


def test_a_file_larger_than_the_records_allowed_is_left_to_the_process(tmp_path):
    big = _write(tmp_path / "big.laz", n=120_000, seed=1)
    small = _write(tmp_path / "small.laz", n=10_000, seed=2)
    with EarlyReads([big, small], max_ahead=110_000 * 36) as early:
        assert early.wait_idle(60)
        assert early.decoded == 1 and early.take(big) is None  # refused by the helper, not decoded
        pool = DecodePool(0, early=early)
        assert_same_cloud(pool.read(big), iter_points_cloud(big))
        assert_same_cloud(pool.read(small), iter_points_cloud(small))
        assert pool.helped == 1


def test_bad_files_give_the_errors_of_iter_points(tmp_path):
    cut, garbage, notlas = bad_laz_copies(_write(tmp_path / "good.laz", n=60_000))
    after = _write(tmp_path / "after.laz", n=20_000, seed=5)
    with EarlyReads([cut, notlas, garbage, after]) as early:
        assert early.wait_idle(60)
        pool = DecodePool(0, early=early)
        assert_errors_of_iter_points(pool.read, (cut, notlas, garbage))
        # decoded by the helper, or read here if the garbage killed it: the same cloud
        assert_same_cloud(pool.read(after), iter_points_cloud(after))
        assert early._held == 0


def test_a_killed_helper_leaves_the_files_to_the_process(tmp_path):
    files = [_write(tmp_path / f"f{i}.laz", n=10_000, seed=i) for i in range(3)]
    with EarlyReads(files, max_ahead=10_000 * 36) as early:
        assert early.wait_idle(60)
        for _sock, proc in early._helpers:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
        pool = DecodePool(0, early=early)
        for p in files:
            assert_same_cloud(pool.read(p), iter_points_cloud(p))
        assert early.wait_idle(10)


def test_helper_off_by_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("AERIALMAP_READ_HELPER", "0")
    p = _write(tmp_path / "a.laz")
    with EarlyReads([p]) as early:
        assert early.size == 0 and early.take(p) is None


def _job(tmp_path, **extra):
    tiles = tmp_path / "tiles"
    tiles.mkdir(exist_ok=True)
    for i in range(2):
        _write(tiles / f"t{i}.laz", n=2_000, seed=i)
    (tiles / "plain.las").write_bytes((tiles / "t0.laz").read_bytes()[:0])  # not LAZ: never early
    job = tmp_path / "job.yaml"
    job.write_text(yaml.safe_dump({"tiles": "tiles/*.la[sz]", "output": {"dir": "out"}, **extra}))
    return job, sorted(tiles.glob("*.laz"))


def test_early_tiles_of_a_job(tmp_path, monkeypatch):
    monkeypatch.delenv("AERIALMAP_SCHEDULER", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    job, laz = _job(tmp_path)
    assert early_tiles(job) == [p.resolve() for p in laz]  # auto on 2 cores: in this process
    assert early_tiles(job, scheduler="local") == [] and early_tiles(job, workers=2) == []
    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    assert early_tiles(job) == [] and early_tiles(job, scheduler="sync") == [p.resolve() for p in laz]
    monkeypatch.setenv("AERIALMAP_SCHEDULER", "tcp://10.0.0.1:8786")
    assert early_tiles(job) == []
    monkeypatch.delenv("AERIALMAP_SCHEDULER")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "report.json").write_text("{}")  # a rerun: few tiles to read, none decoded early
    assert early_tiles(job, scheduler="sync") == []
    assert early_tiles(job, scheduler="sync", force=True) == [p.resolve() for p in laz]
    job2, _ = _job(tmp_path, run={"scheduler": "local"})
    assert early_tiles(job2) == [] and early_tiles(job2, scheduler="sync", force=True)
    url = tmp_path / "url.yaml"
    url.write_text(yaml.safe_dump({"tiles": ["https://example.org/a.laz"], "output": {"dir": "o"}}))
    assert early_tiles(url, scheduler="sync") == []
    broken = tmp_path / "broken.yaml"
    broken.write_text("tiles: [unclosed")
    assert early_tiles(broken, scheduler="sync") == [] and early_tiles(tmp_path / "missing.yaml") == []


def _with_helper(files) -> str:
    """Python lines starting early reads of ``files`` whose helper decoded one and waits."""
    return f"""from aerialmap.io.early import EarlyReads
early = EarlyReads({[str(f) for f in files]!r}, max_ahead=10_000 * 36)  # one file, then the helper waits
assert early.wait_idle(60) and early.decoded == 1
print(early._helpers[0][1].pid, flush=True)"""


def test_ctrl_c_reaches_the_helper_which_leaves_it_to_the_owner(tmp_path):
    import subprocess
    import sys

    files = [_write(tmp_path / f"f{i}.laz", n=10_000, seed=i) for i in range(3)]
    script = interrupt_script(_with_helper(files), "early._helpers[0][1]", "early.close()")
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60,
                       start_new_session=True)
    assert r.stdout.split()[1:] == ["interrupted", "True", "True"], r.stdout + r.stderr
    assert "Traceback" not in r.stderr, r.stderr


def test_a_killed_owner_leaves_no_helper_behind(tmp_path):
    import subprocess
    import sys
    import time

    files = [_write(tmp_path / f"f{i}.laz", n=10_000, seed=i) for i in range(3)]
    owner = subprocess.Popen([sys.executable, "-c", _with_helper(files) + "\nimport time\ntime.sleep(60)"],
                             stdout=subprocess.PIPE, text=True, start_new_session=True)
    helper = int(owner.stdout.readline())
    os.kill(owner.pid, signal.SIGKILL)
    owner.wait()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:  # the helper reads the end of its socket and exits
        try:
            with open(f"/proc/{helper}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                    break  # exited (a zombie until init reaps it)
        except FileNotFoundError:
            break
        time.sleep(0.1)
    else:
        os.kill(helper, signal.SIGKILL)
        raise AssertionError("the helper outlived its owner")


def test_early_laz_of_a_list_of_tiles(tmp_path, monkeypatch):
    monkeypatch.delenv("AERIALMAP_SCHEDULER", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    _job(tmp_path)
    tiles = tmp_path / "tiles"
    laz = [p.resolve() for p in sorted(tiles.glob("*.laz"))]
    assert early_laz([tiles], first_run=True) == laz  # a folder: its LAZ files, not its LAS file
    assert early_laz([str(tiles / "*.la[sz]")], first_run=True) == laz
    assert early_laz([tiles], first_run=False) == []  # a rerun
    assert early_laz([tiles], first_run=True, scheduler="local") == []
    assert early_laz([tiles, "https://example.org/a.laz"], first_run=True) == []
    assert early_laz([tmp_path / "missing.laz"], first_run=True) == []


def test_records_decoded_in_the_process_give_the_clouds_of_iter_points(tmp_path):
    # what a Dask worker's early task decodes (decode_laz_records) and its store fills (RecordsReader)
    files = [_write(tmp_path / f"f{i}.laz", fmt=fmt, n=n, seed=i)
             for i, (fmt, n) in enumerate([(3, 5_000), (7, 120_000), (8, 90_000)])]
    for p in files:
        for crs in (None, "EPSG:2154"):
            reader = RecordsReader(decode_laz_records(p))
            assert_same_cloud(reader.read(p, crs=crs), iter_points_cloud(p, crs=crs))
            assert reader.used
    # records of another file (a tile rewritten since), or records already let go: not taken, the file is read
    gone = decode_laz_records(files[2])
    gone.data = None
    for reader in (RecordsReader(decode_laz_records(files[1])), RecordsReader(gone)):
        assert_same_cloud(reader.read(files[2]), iter_points_cloud(files[2]))
        assert not reader.used
    # Dask counts the records in a worker's memory (and weighs them when it places the store)
    from dask.sizeof import sizeof

    got = decode_laz_records(files[1])
    assert got.nbytes == 120_000 * 36 and sizeof(got) >= got.nbytes
    # broken files decode to nothing (the corrupt chunk table is refused before lazrs could abort this
    # process) and their store gives iter_points' errors
    bad = bad_laz_copies(files[1])
    assert [decode_laz_records(b) for b in bad] == [None, None, None]
    assert_errors_of_iter_points(lambda b: RecordsReader(decode_laz_records(b)).read(b), bad)


def test_early_tiles_of_a_job_on_a_cluster(tmp_path, monkeypatch):
    monkeypatch.delenv("AERIALMAP_SCHEDULER", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    job, laz = _job(tmp_path)
    address = "tcp://127.0.0.1:8786"
    assert job_scheduler(job) == "sync" and job_scheduler(job, address) == address
    assert early_tiles(job, scheduler=address, on="cluster") == [p.resolve() for p in laz]
    assert early_tiles(job, scheduler=address) == [] and early_tiles(job, on="cluster") == []
    assert early_tiles(job, scheduler="local", on="cluster") == []
    monkeypatch.setenv("AERIALMAP_SCHEDULER", address)  # the address from the environment
    assert job_scheduler(job) == address and early_tiles(job, on="cluster") == [p.resolve() for p in laz]
    assert job_scheduler(tmp_path / "missing.yaml") is None
