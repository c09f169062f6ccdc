"""A unit of tiles started while its ground block still runs (the in-process scheduler's overlap): the unit
reads, sorts and runs its PCA kernel first and takes the block's DTM once it exists; its outputs are byte
for byte those of the unit run after its block."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_batch_common import survey_with_model, tree_bytes

from aerialmap.batch.execute import _execute_sync
from aerialmap.batch.tiles import build_index
from aerialmap.batch.tilework import process_unit, run_ground, run_store
from aerialmap.batch.work import make_tasks, make_units, plan_ground_pass, unit_groups


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("overlap")
    paths, model, _vehicle = survey_with_model(d)
    return d, paths, model


def plan(paths, model, out: Path, max_halo_share: float | None = None):
    """Stores, ground blocks (two) and units (one tile each) of the survey, written under ``out``."""
    index = build_index(paths)
    tasks = make_tasks(index, model, out, tile_dir=lambda n: out / "tiles" / n, dtm=True, geometry=True,
                       probabilities=True)
    groups = unit_groups(tasks, unit_points=10**9)
    planned, stores, grounds, block_of = plan_ground_pass(tasks, index, out / ".work", parallel=2, groups=groups,
                                                         max_halo_share=max_halo_share)
    by_name = {t.tile.name: t for t in planned}
    units = make_units([[by_name[t.tile.name] for t in g] for g in groups], {t.tile.name for t in tasks})
    return units, stores, grounds, block_of


@pytest.fixture(scope="module")
def after(data):
    """The reference: every block's ground done before its units start (ground_ready None); each test
    that compares with it gets it whichever worker runs the test."""
    d, paths, model = data
    units, stores, grounds, block_of = plan(paths, model, d / "after")
    assert len(grounds) == 2 and len(units) >= 2 and all(len(u.tasks) >= 1 for u in units)
    for st in stores:
        assert run_store(st)["ok"]
    for g in grounds:
        assert run_ground(g)["ok"]
    recs = [r for u in units for r in process_unit(u)]
    return tree_bytes(d / "after" / "tiles"), recs


def test_unit_started_before_its_ground_block_writes_the_same_bytes(data, after):
    d, paths, model = data
    a, recs_after = after
    # during: the ground block computed only when the unit asks for it, i.e. after its points were read,
    # sorted and their PCA computed (the block's raster does not exist before)
    units, stores, grounds, block_of = plan(paths, model, d / "during")
    for st in stores:
        assert run_store(st)["ok"]
    by_block = {g.name: g for g in grounds}
    asked = []

    def ready(g):
        def wait():
            asked.append((g.name, Path(g.out).exists()))
            if not Path(g.out).exists():
                assert run_ground(g)["ok"]
        return wait

    recs_during = [r for u in units for r in process_unit(u, ready(by_block[block_of[u.tasks[0].tile.name]]))]
    assert [a for a in asked if not a[1]] and {a[0] for a in asked} == set(by_block)
    assert [r["status"] for r in recs_during] == ["ok"] * len(recs_during) == [r["status"] for r in recs_after]
    b = tree_bytes(d / "during" / "tiles")
    assert a.keys() == b.keys() and len(a) == 4 * len(paths)  # classes, probabilities, DTM, geometry
    assert a == b
    for ra, rb in zip(recs_after, recs_during, strict=True):
        assert (ra["name"], ra["cells"], ra["halo_points"], ra["unclassified_cells"]) == \
            (rb["name"], rb["cells"], rb["halo_points"], rb["unclassified_cells"])


def test_sync_scheduler_overlaps_and_reports_every_block(data, after):
    d, paths, model = data
    units, stores, grounds, block_of = plan(paths, model, d / "sync")
    results, blocks = {}, []
    _execute_sync(units, None, lambda t, r: results.__setitem__(t.tile.name, r), stores, grounds, block_of,
                  blocks.append)
    assert sorted(results) == sorted(t.tile.name for u in units for t in u.tasks)
    assert all(r["status"] == "ok" for r in results.values())
    assert [b["name"] for b in blocks] == [g.name for g in grounds] and all(b["ok"] for b in blocks)
    assert tree_bytes(d / "sync" / "tiles") == after[0]


def test_a_failed_ground_block_fails_its_units_with_the_reason(data):
    d, paths, model = data
    units, stores, grounds, block_of = plan(paths, model, d / "failed")
    for st in stores:
        assert run_store(st)["ok"]
    g = grounds[0]
    # point stores of another key (as if stale): none is read, the block has no points and fails
    broken = type(g)(**{**g.__dict__, "stores": {n: (f, "stale") for n, (f, _k) in g.stores.items()}})
    mine = [u for u in units if block_of[u.tasks[0].tile.name] == g.name]
    recs = [r for u in mine for r in process_unit(u, lambda: run_ground(broken))]
    assert recs and all(r["status"] == "error" for r in recs)
    assert all("ground pass of the tile's block failed" in r["error"] and "no points" in r["error"]
               for r in recs)
    assert not any((d / "failed" / "tiles" / r["name"] / "tile.json").exists() for r in recs)


def test_one_ground_block_when_two_would_filter_much_more_writes_the_same_bytes(data, after):
    d, paths, model = data
    # the 120 m survey's two blocks each take a 48 m ground halo: together 1.7 x the points of one block
    two = plan(paths, model, d / "share", max_halo_share=10.0)[2]
    assert len(two) == 2 and sum(g.points for g in two) > 1.3 * sum(t.count for t in build_index(paths).tiles)
    units, stores, grounds, block_of = plan(paths, model, d / "one", max_halo_share=1.3)
    assert len(grounds) == 1 and set(block_of.values()) == {grounds[0].name}
    results = {}
    _execute_sync(units, None, lambda t, r: results.__setitem__(t.tile.name, r), stores, grounds, block_of, None)
    assert all(r["status"] == "ok" for r in results.values()) and len(results) == len(paths)
    assert tree_bytes(d / "one" / "tiles") == after[0]


def test_stores_decoded_by_helper_processes_write_the_same_bytes_and_errors(data, tmp_path, monkeypatch):
    from aerialmap.batch.execute import _decode_pool

    d, paths, model = data
    # a copy of the survey whose last tile is cut short after its header (the header check passes, the
    # decoding fails): the same one-line error in its record with the helpers and without
    src = tmp_path / "tiles"
    src.mkdir()
    copies = []
    for p in paths:
        (src / p.name).write_bytes(p.read_bytes())
        copies.append(src / p.name)
    raw = copies[-1].read_bytes()
    copies[-1].write_bytes(raw[:len(raw) * 2 // 3])
    out = {}
    for helpers in ("1", "0"):
        monkeypatch.setenv("AERIALMAP_READ_HELPER", helpers)
        units, stores, grounds, block_of = plan(copies, model, tmp_path / f"helpers{helpers}")
        pool = _decode_pool(stores)
        assert (pool is not None and pool.size == 2) == (helpers == "1")
        if pool is not None:
            pool.close()
        results: dict = {}
        _execute_sync(units, None, lambda t, r, res=results: res.__setitem__(t.tile.name, r), stores, grounds,
                      block_of, None)
        out[helpers] = results, tree_bytes(tmp_path / f"helpers{helpers}" / "tiles")
    (with_, bytes1), (without, bytes0) = out["1"], out["0"]
    assert bytes1 == bytes0 and bytes1
    bad = copies[-1].stem
    assert with_[bad]["status"] == without[bad]["status"] == "error"
    assert with_[bad]["error"] == without[bad]["error"] and str(copies[-1]) in with_[bad]["error"]
    assert {n: r["status"] for n, r in with_.items()} == {n: r["status"] for n, r in without.items()}


def test_stores_from_early_reads_and_units_written_behind_write_the_same_bytes(data, after):
    from aerialmap.io.early import EarlyReads

    d, paths, model = data
    units, stores, grounds, block_of = plan(paths, model, d / "early")
    # the helper decoded every tile before the run (as during the command's imports), in the reverse order
    # of the stores' need; each unit's tiles are written while the next unit computes
    early = EarlyReads(list(reversed(paths)))
    assert early.wait_idle(60) and early.decoded == len(paths)
    results: dict = {}
    _execute_sync(units, None, lambda t, r: results.__setitem__(t.tile.name, r), stores, grounds, block_of,
                  None, early)
    assert early.taken == len(stores) == len(paths) and early._helpers == []  # closed with the stores
    assert all(r["status"] == "ok" for r in results.values()) and len(results) == len(paths)
    assert all(results[r["name"]]["outputs"].keys() == r["outputs"].keys() for r in after[1])
    assert tree_bytes(d / "early" / "tiles") == after[0]


def test_units_too_large_to_write_behind_are_written_in_turn_with_the_same_bytes(data, after, monkeypatch):
    """Every unit above the write-behind size (here: all) is written in the main thread once computed,
    nothing else held: the same records, in the same order, and the same bytes as written behind."""
    from aerialmap.batch import execute

    d, paths, model = data
    monkeypatch.setattr(execute, "WRITE_BEHIND_POINTS", 0)
    units, stores, grounds, block_of = plan(paths, model, d / "in_turn")
    order: list[str] = []
    results: dict = {}

    def on_result(t, r):
        order.append(t.tile.name)
        results[t.tile.name] = r

    _execute_sync(units, None, on_result, stores, grounds, block_of, None)
    assert sorted(order) == sorted(t.tile.name for u in units for t in u.tasks) and len(set(order)) == len(order)
    assert all(r["status"] == "ok" for r in results.values())
    assert tree_bytes(d / "in_turn" / "tiles") == after[0]
