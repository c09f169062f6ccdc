"""The classify tool chain on a synthetic survey: strips equal the whole-grid run."""

import numpy as np
import pytest

from aerialmap.classify.context import ModelConfig, train_cell_model
from aerialmap.classify.labels import labels_from_point_classes
from aerialmap.classify.mlp import MLPConfig
from aerialmap.features.stack import FeatureConfig, compute_features
from aerialmap.grid import Grid
from aerialmap.pipeline import classify_cloud, classify_cloud_strips
from aerialmap.synth.aerial import SurveyConfig, make_survey


@pytest.fixture(scope="module")
def survey_and_model():
    s = make_survey(SurveyConfig(size_m=(60.0, 60.0), seed=0))
    c = s.cloud
    fc = FeatureConfig()
    g = Grid.from_points(c.x, c.y, fc.cell_size, c.crs)
    cube = compute_features(c, g, fc)
    truth = labels_from_point_classes(c.x, c.y, s.point_class, g, 4)
    model = train_cell_model([cube], [truth], s.class_names, feature_config=fc,
                             config=ModelConfig(mlp=MLPConfig(hidden=(8,), steps=300, batch_per_class=16),
                                                context_iterations=2))
    return s, g, model


def test_strips_equal_whole_grid(survey_and_model):
    s, g, model = survey_and_model
    whole_c, whole_p, cube = classify_cloud(s.cloud, model, grid=g)
    res = classify_cloud_strips(s.cloud, model, grid=g, max_cells=g.cols * 20)  # strips of 20 rows
    assert res.grid == g and res.classes.shape == g.shape
    assert -(-g.rows // 20) >= 5
    same = res.classes == whole_c
    assert same.mean() > 0.999
    ok = ~np.isnan(whole_p)
    assert np.array_equal(ok, ~np.isnan(res.probs))
    assert np.abs(res.probs[ok] - whole_p[ok]).max() < 1e-4


def test_classified_map_matches_truth(survey_and_model):
    s, g, model = survey_and_model
    res = classify_cloud_strips(s.cloud, model, grid=g)
    truth = labels_from_point_classes(s.cloud.x, s.cloud.y, s.point_class, g, 4)
    m = truth >= 0
    assert (res.classes[m] == truth[m]).mean() > 0.9  # trained on all cells: a sanity bound, not accuracy


def test_keep_freed_memory_reuses_released_arrays():
    """After keep_freed_memory, a released 200 MB array stays with the process (no fresh pages next time)."""
    import subprocess
    import sys

    code = (
        "import numpy as np, psutil\n"
        "from aerialmap.util import keep_freed_memory\n"
        "p = psutil.Process()\n"
        "ok = keep_freed_memory()\n"
        "a = np.ones(25_000_000); base = p.memory_info().rss; del a\n"
        "kept = p.memory_info().rss\n"
        "b = np.ones(25_000_000); again = p.memory_info().rss\n"
        "print(ok, kept > 0.9 * base, again < base + 50e6)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["True", "True", "True"]


def test_keep_freed_memory_shares_freed_memory_between_threads():
    """Memory the main thread frees is reused by another thread (one malloc arena: with one per thread,
    the thread's 200 MB array took fresh pages beside the 200 MB freed)."""
    import subprocess
    import sys

    code = (
        "import threading, numpy as np, psutil\n"
        "from aerialmap.util import keep_freed_memory\n"
        "p = psutil.Process()\n"
        "ok = keep_freed_memory()\n"
        "a = np.ones(25_000_000); base = p.memory_info().rss; del a\n"
        "seen = []\n"
        "def other():\n"
        "    b = np.ones(25_000_000); seen.append(p.memory_info().rss)\n"
        "t = threading.Thread(target=other); t.start(); t.join()\n"
        "print(ok, seen[0] < base + 50e6)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["True", "True"]


@pytest.mark.parametrize("features, mlp", [
    # a finer local window (window statistics and projection in separate passes) and cell-moment PCA
    ({"local_window": 3, "pca_method": "moments"}, MLPConfig(hidden=(6,), steps=200, batch_per_class=16)),
    # two hidden layers: the chain runs through torch on the concatenated strip blocks
    ({"groups": ("height", "intensity", "pca")}, MLPConfig(hidden=(6, 5), steps=200, batch_per_class=16)),
])
def test_strips_equal_whole_grid_other_settings(features, mlp):
    s = make_survey(SurveyConfig(size_m=(36.0, 36.0), seed=3))
    c = s.cloud
    fc = FeatureConfig(**features)
    g = Grid.from_points(c.x, c.y, fc.cell_size, c.crs)
    cube = compute_features(c, g, fc)
    truth = labels_from_point_classes(c.x, c.y, s.point_class, g, 4)
    present = sorted(set(truth[(truth >= 0) & cube.valid].tolist()))
    remap = np.full(5, -1, np.int16)
    remap[present] = np.arange(len(present))
    truth = np.where(truth >= 0, remap[np.clip(truth, 0, 4)], -1).astype(np.int16)
    model = train_cell_model([cube], [truth], [s.class_names[i] for i in present], feature_config=fc,
                             config=ModelConfig(mlp=mlp, context_iterations=2))
    whole_c, whole_p, _ = classify_cloud(c, model, grid=g)
    res = classify_cloud_strips(c, model, grid=g, max_cells=g.cols * 17)
    assert -(-g.rows // 17) >= 5
    assert (res.classes == whole_c).mean() > 0.999
    ok = ~np.isnan(whole_p)
    assert np.array_equal(ok, ~np.isnan(res.probs))
    assert np.abs(res.probs[ok] - whole_p[ok]).max() < 1e-4


WARM_CHECK = """
import json, sys
import numpy as np
from aerialmap.classify.context import CellModel
from aerialmap.io.cellmodel import read_cell_model_state
from aerialmap.models import resolve_model
from aerialmap.io.pointcloud import read_points
from aerialmap import pipeline
from aerialmap.features.stack import available_groups, cell_order, sort_points
from aerialmap.features import _cell_kernels, _terrain_kernels
from aerialmap.classify import _chain_kernels

model = CellModel.from_state(read_cell_model_state(resolve_model("lidarhd")))
cloud = read_points(sys.argv[1], classification=False)
g = pipeline.grid_for(cloud, model.feature_config.cell_size)
groups = available_groups(cloud, model.groups)
part, order, start = cell_order(cloud, g)
sp = sort_points(part, g, model.feature_config, tuple(groups), None, order=(order, start))
kernels = [_cell_kernels.cell_channels, _cell_kernels.window_project, _cell_kernels._log1p_into,
           _terrain_kernels.height_counts, _chain_kernels.mlp_head, _chain_kernels.neighbour_mean,
           _chain_kernels.classes_and_nan]
before = [len(k.signatures) for k in kernels]
pipeline._warm_up(sp, model, True)
warmed = [len(k.signatures) for k in kernels]
pipeline.WARM_UP_POINTS = 10**12  # the run itself warms nothing more
res = pipeline.classify_cloud_strips(read_points(sys.argv[1], classification=False), model)
after = [len(k.signatures) for k in kernels]
np.save(sys.argv[2], res.classes)
print(json.dumps({"before": before, "warmed": warmed, "after": after}))
"""


def test_warm_up_loads_the_kernels_the_run_uses(shared_data, tmp_path):
    """The warm-up (kernels of the steps after the ground model, loaded while it runs) calls every later
    kernel with the signatures of the real run: in a fresh process the run adds no signature of its own,
    and its classes are those of a run without the warm-up."""
    import json
    import subprocess
    import sys

    from aerialmap.classify.context import CellModel
    from aerialmap.io.cellmodel import read_cell_model_state
    from aerialmap.io.pointcloud import read_points
    from aerialmap.models import resolve_model

    tile = shared_data("lidar", "ign_tiles", "test_data_77050_627755_LA93_IGN69.laz")
    r = subprocess.run([sys.executable, "-c", WARM_CHECK, str(tile), str(tmp_path / "c.npy")], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    info = json.loads(r.stdout.strip().splitlines()[-1])
    assert all(w > b for w, b in zip(info["warmed"], info["before"])), info  # each kernel loaded by the warm-up
    assert info["after"] == info["warmed"], info  # and the run needed no other signature
    model = CellModel.from_state(read_cell_model_state(resolve_model("lidarhd")))
    want = classify_cloud_strips(read_points(tile, classification=False), model)
    assert np.array_equal(np.load(tmp_path / "c.npy"), want.classes)


def test_given_dtm_as_array_or_callable(survey_and_model):
    """A DTM given beforehand (array, or a callable called in the ground thread) gives the run's classes
    and probabilities bit for bit; a DTM of the wrong shape is refused in one line."""
    from aerialmap.errors import ModelError

    s, g, model = survey_and_model
    c = s.cloud
    want = classify_cloud_strips(c, model, grid=g)
    dtm = want.dtm.copy()  # the ground model's own DTM (of the sorted points)
    calls = []

    def later():
        calls.append(1)
        return dtm

    for given in (dtm, later):
        got = classify_cloud_strips(c, model, grid=g, dtm=given)
        assert np.array_equal(got.classes, want.classes)
        assert np.array_equal(got.probs, want.probs, equal_nan=True)
    assert calls == [1]
    with pytest.raises(ModelError, match="DTM has shape"):
        classify_cloud_strips(c, model, grid=g, dtm=lambda: dtm[1:])


def test_classify_tool_writes_the_strips_result(survey_and_model, tmp_path):
    """classify_tool's products (the probabilities written from the chain's cell layout by this thread, the
    DTM and classes in writer threads, geometry.tif during the features) hold the values of
    classify_cloud_strips on the same file, and GDAL's block cache is restored once the job ends."""
    import ctypes

    from aerialmap.io.cellmodel import write_cell_model
    from aerialmap.io.pointcloud import read_points, write_las
    from aerialmap.io.raster import (
        _loaded_libgdal,
        read_class_raster,
        read_geometry_raster,
        read_probability_raster,
        read_raster,
    )
    from aerialmap.jobs.classify import classify_tool

    s, _, model = survey_and_model
    las = write_las(tmp_path / "s.laz", s.cloud, point_format=7)
    write_cell_model(tmp_path / "m.aerialmap", model)
    lib = _loaded_libgdal()
    if lib is not None:
        lib.GDALGetCacheMax64.restype = ctypes.c_int64
        before = lib.GDALGetCacheMax64()
    r = classify_tool(las, tmp_path / "m.aerialmap", tmp_path / "out")
    want = classify_cloud_strips(read_points(las, classification=False), model)
    cls, grid, names, _ = read_class_raster(r["classes"])
    assert names == list(model.class_names) and grid.shape == want.grid.shape
    assert np.array_equal(cls, want.classes)
    probs, _, _ = read_probability_raster(r["probabilities"])
    assert np.array_equal(probs, want.probs.astype(np.float64), equal_nan=True)
    dtm, _, meta = read_raster(r["dtm"])
    assert meta["dtype"] == "float32" and np.array_equal(dtm, want.dtm.astype(np.float32))
    bands, _, bnames, _, _ = read_geometry_raster(r["geometry"])
    assert bnames == list(want.geometry.names)
    assert np.array_equal(bands, want.geometry.bands, equal_nan=True)
    assert (tmp_path / "out" / "classes.png").stat().st_size > 0
    if lib is not None:
        assert lib.GDALGetCacheMax64() == before
