"""Shared data of the batch tests: small synthetic tiles, a tiny model and job configs (no tests here)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from aerialmap.classify.context import ModelConfig
from aerialmap.classify.mlp import MLPConfig
from aerialmap.features.ground import GroundConfig
from aerialmap.features.stack import FeatureConfig
from aerialmap.io.pointcloud import PointCloud, read_points
from aerialmap.io.synth import write_survey
from aerialmap.jobs.train import train_tool
from aerialmap.pipeline import PipelineConfig
from aerialmap.synth.aerial import SurveyConfig, make_tiles

# 4 x 1 tiles of 30 m x 40 m: the halo (about 51 m with this ground config) is smaller than the distance
# between the first and the last tile (60 m), so interior tiles really depend on reading their neighbours'
# points by bounding box, and the end tiles do not reach each other
SURVEY = SurveyConfig(size_m=(120.0, 40.0), origin=(500000.0, 4100000.0), density_per_m2=6.0, seed=3)
N_X, N_Y = 4, 1

PIPELINE = PipelineConfig(
    classes="default",
    # a small ground window, two refinement passes, one final pass and a small noise window keep the
    # ground halo at 48 m (ground.required_halo_m; the default's three final passes and 24 m window: 91.5 m)
    features=FeatureConfig(ground=GroundConfig(max_window_m=4.0, refine_passes=2, final_passes=1,
                                               noise_window_m=8.0)),
    model=ModelConfig(mlp=MLPConfig(hidden=(16,), steps=300, batch_per_class=32, lr=0.03),
                      context_iterations=1),
)

VEHICLE_YAML = """
name: test_ugv
classes: {road: 40, grass: 100, tree: 180, building: impassable}
unknown: 150
radius_m: 0.6
"""


def write_tiles(folder: Path, survey: SurveyConfig = SURVEY, n_x: int = N_X, n_y: int = N_Y) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    tiles = make_tiles(survey, n_x, n_y)
    return [write_survey(t, folder / f"tile_{i}.laz") for i, t in enumerate(tiles)]


def train_model(paths: list[Path], out: Path) -> Path:
    train_tool(paths, out, config=PIPELINE, truth="asprs")
    return out


def survey_with_model(d: Path) -> tuple[list[Path], Path, Path]:
    """The synthetic survey's tiles in ``d/tiles``, a model trained on them (``d/model.pt``, its training
    warnings silenced) and the test vehicle (``d/vehicle.yaml``): what the batch test modules share."""
    import warnings

    paths = write_tiles(d / "tiles")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = train_model(paths, d / "model.pt")
    vehicle = d / "vehicle.yaml"
    vehicle.write_text(VEHICLE_YAML)
    return paths, model, vehicle


def merged_cloud(paths: list[Path]) -> PointCloud:
    return PointCloud.concat([read_points(p) for p in paths])


def job_yaml(path: Path, *, tiles, out: Path, model: Path | None = None, vehicle: Path | str | None = "ugv",
             extra: dict | None = None) -> Path:
    doc: dict = {"tiles": str(tiles), "vehicle": None if vehicle is None else str(vehicle), "output": {"dir": str(out)},
                 "pipeline": PIPELINE.model_dump(mode="json"), "run": {"scheduler": "sync"}}
    doc["train"] = {"model": str(model)} if model is not None else {"truth": "asprs", "tiles": ["tile_0*"]}
    for k, v in (extra or {}).items():
        doc[k] = {**doc[k], **v} if isinstance(v, dict) and isinstance(doc.get(k), dict) else v
    path.write_text(yaml.safe_dump(doc))
    return path


def tree_bytes(root: Path, pattern: str = "**/*.tif") -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.glob(pattern))}


def partial_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if ".part" in p.name]


def assert_same_rasters(a: np.ndarray, b: np.ndarray) -> None:
    np.testing.assert_array_equal(a, b)


def tile_against_merged(pts: PointCloud, tile, work, model, cube, grid):
    """Classify one tile on its work grid and check its features and DTM against the merged run.

    Returns ``(classes, rs, cs)``: the tile's classes and its window in the merged grid. The tile's
    features are computed first, because classifying releases the points.
    """
    from aerialmap.batch.tilework import classify_on_grid
    from aerialmap.features.stack import compute_features

    tcube = compute_features(pts, work, model.feature_config, groups=model.groups).crop(tile)
    c, p, dtm, _geometry = classify_on_grid(pts, tile, work, model)
    assert len(pts) == 0 and np.array_equal(~np.isnan(p[..., 0]), c >= 0)
    rs, cs = tile.window_in(grid)
    np.testing.assert_allclose(dtm, cube.dtm[rs, cs], atol=1e-9, rtol=0)
    np.testing.assert_array_equal(tcube.valid, cube.valid[rs, cs])
    np.testing.assert_allclose(tcube.values, cube.values[rs, cs], atol=1e-6, rtol=0, err_msg=str(tile))
    return c, rs, cs
