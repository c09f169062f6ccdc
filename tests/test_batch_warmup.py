"""A batch worker's warm-up (``dask worker --preload aerialmap.batch.tilework``): the compiled kernels of a
unit of tiles are loaded when the worker starts, nothing of the tiny job is left behind, the environment
is as before, and ``AERIALMAP_WORKER_WARMUP=0`` turns it off. Each case runs in a fresh interpreter (a
kernel, once loaded, stays loaded in a process)."""

import json
import os
import subprocess
import sys

# the kernels of a store, a ground block, the features, the chain: called (not inlined) by a unit of tiles
KERNELS = {
    "aerialmap.io._read_kernels": ["fill_records"],
    "aerialmap.features._ground_kernels": ["opening_objects", "resample_separable", "height_above"],
    "aerialmap.features._fill_kernels": ["thin_plate_layout", "jacobi_relax"],
    "aerialmap.features._pca_kernels": ["_radius_features_tasks"],
    "aerialmap.features._cell_kernels": ["cell_channels", "window_project"],
    "aerialmap.classify._chain_kernels": ["mlp_head", "neighbour_mean"],
}

CHILD = f"""
import importlib, json, os, tempfile
from aerialmap.batch import tilework
tilework.dask_setup()
kernels = {KERNELS!r}
loaded = {{f"{{m}}.{{k}}": len(getattr(importlib.import_module(m), k).signatures) > 0
          for m, ks in kernels.items() for k in ks}}
print(json.dumps({{"loaded": loaded, "left": sorted(os.listdir(tempfile.gettempdir())),
                  "helper_env": os.environ.get("AERIALMAP_READ_HELPER")}}))
"""


def _child(tmp_path, **env):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    e = {**os.environ, "TMPDIR": str(tmp), **env}
    e.pop("AERIALMAP_READ_HELPER", None)
    out = subprocess.run([sys.executable, "-c", CHILD], env=e, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_preload_loads_the_unit_kernels_and_leaves_nothing(tmp_path):
    r = _child(tmp_path)
    assert all(r["loaded"].values()), [k for k, v in r["loaded"].items() if not v]
    assert r["left"] == []  # the tiny job's folder is removed
    assert r["helper_env"] is None  # the read helpers' switch is restored


def test_warmup_off(tmp_path):
    r = _child(tmp_path, AERIALMAP_WORKER_WARMUP="0")
    # the imports alone load no kernel: the warm-up is what loaded them above
    assert not any(r["loaded"].values()), [k for k, v in r["loaded"].items() if v]
    assert r["left"] == []
