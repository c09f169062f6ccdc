"""Built-in models: the shipped file loads, its card is honest, names resolve, unknown names are one line."""

import json

import numpy as np
import pytest
import rasterio

from aerialmap.classify.context import CellModel
from aerialmap.cli import main
from aerialmap.errors import ModelError
from aerialmap.models import builtin_names, list_models, model_card, resolve_model
from aerialmap.synth.aerial import SurveyConfig, make_survey, write_survey


def test_lidarhd_ships_with_a_card_that_matches_its_model():
    assert "lidarhd" in builtin_names()
    card = model_card("lidarhd")
    model = CellModel.load(resolve_model("lidarhd"))
    assert model.class_names == card.classes
    assert {"ground", "building", "tree"} <= set(model.class_names)
    # the model is applied to tiles without colour: it must not need colour features
    assert not any(n.startswith(("hue_", "saturation", "value")) for n in model.feature_names)
    assert card.cells == model.info["train_cells"] > 100_000
    assert card.size_bytes < 1_000_000  # small enough to live in the package
    assert all(not str(p).startswith("/") for p in card.trained_on)  # no paths of the build machine


def test_figures_on_the_card_are_out_of_sample():
    for card in list_models():
        if card.figures:
            assert "leave one" in card.protocol
            assert all(0 <= v <= 100 for k, v in card.figures.items() if not k.startswith("routes_"))


def test_a_file_wins_over_a_builtin_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "lidarhd").write_bytes(b"x")
    assert resolve_model("lidarhd") == tmp_path.joinpath("lidarhd").relative_to(tmp_path)


@pytest.mark.parametrize("value, words", [("nosuchmodel", "aerialmap models"), (".", "folder")])
def test_unknown_model_is_one_clear_error(value, words):
    with pytest.raises(ModelError, match=words):
        resolve_model(value)


def test_models_command_lists_the_builtins(capsys):
    assert main(["models"]) == 0
    out = capsys.readouterr().out
    assert "lidarhd" in out and "building" in out and "--model lidarhd" in out
    assert main(["models", "--json"]) == 0
    cards = json.loads(capsys.readouterr().out)
    assert [c["name"] for c in cards] == builtin_names()


def test_classify_with_the_builtin_model_by_name(tmp_path):
    s = make_survey(SurveyConfig(size_m=(40.0, 40.0), seed=3))
    las = write_survey(s, tmp_path / "s.laz")
    out = tmp_path / "cls"
    assert main(["classify", str(las), "--model", "lidarhd", "--out", str(out), "-q"]) == 0
    with rasterio.open(out / "classes.tif") as src:
        assert src.tags()["classes"] == ",".join(model_card("lidarhd").classes)
        data = src.read(1)
    names = model_card("lidarhd").classes
    # the synthetic survey's buildings are found by a model that never saw it
    assert (s.point_class == s.class_names.index("building")).any()
    assert (data == names.index("building")).mean() > 0.02
    assert np.isin(np.unique(data), list(range(len(names))) + [255]).all()


def test_classify_with_unknown_model_name_is_one_line(tmp_path, capsys):
    s = make_survey(SurveyConfig(size_m=(20.0, 20.0), seed=1))
    las = write_survey(s, tmp_path / "s.laz")
    assert main(["classify", str(las), "--model", "lidarhdd", "--out", str(tmp_path / "o")]) == 2
    err = [e for e in capsys.readouterr().err.strip().splitlines() if not e.startswith("warning:")]
    assert len(err) == 1 and "aerialmap models" in err[0]
