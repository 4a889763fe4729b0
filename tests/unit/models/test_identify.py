"""``fusemap models identify``: what an ONNX file is to FuseMap and whether it fits, on the
committed models, a model of no kind FuseMap runs and files that are no model."""

from __future__ import annotations

import json

import pytest

from fusemap.cli import main
from fusemap.models.identify import identify
from fusemap.sim.world import World

WEIGHTS = "fusemap/models/weights"


@pytest.fixture(scope="module")
def frame():
    return next(iter(World.build("miniroom:1", 0, "day").frames(1, 320, 240)))


@pytest.mark.parametrize("name, kind, branch, setting", [
    ("instance2d.onnx", "instance2d", "2d", "FUSEMAP_DETECTOR2D_MODEL=instance2d"),
    ("pointcls.onnx", "segments", "3d", "FUSEMAP_POINTCLS_MODEL="),
    ("votenet.onnx", "votenet", "3d", "FUSEMAP_VOTENET_MODEL="),
])
def test_the_committed_models_are_named_and_fit(name, kind, branch, setting, frame, capsys):
    ident = identify(f"{WEIGHTS}/{name}", frame)
    assert (ident.kind, ident.branch, ident.fits) == (kind, branch, True), ident.reason
    assert ident.classes["count"] == 31 and ident.classes["same_as_ours"] and setting in ident.settings
    assert "a 320x240 frame gave" in ident.reason and len(ident.sha256) == 64
    assert main(["models", "identify", f"{WEIGHTS}/{name}"]) == 0
    assert f"kind      {kind}" in capsys.readouterr().out


def test_an_onnx_model_of_another_kind_and_a_file_that_is_no_model_do_not_fit(tmp_path, frame, capsys):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper
    g = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 8, 8])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3, 8, 8])])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, tmp_path / "other.onnx")
    assert main(["models", "identify", str(tmp_path / "other.onnx"), "--json"]) == 2
    ident = json.loads(capsys.readouterr().out)
    assert ident["kind"] is None and not ident["fits"] and ident["inputs"] == {"x": [1, 3, 8, 8]}
    assert "of no kind FuseMap runs" in ident["reason"] and "instance2d: wrong kind of model" in ident["reason"]
    (tmp_path / "notes.onnx").write_text("not a model")
    assert main(["models", "identify", str(tmp_path / "notes.onnx")]) == 2
    assert "not a loadable ONNX model" in capsys.readouterr().out
    assert identify(tmp_path / "missing.onnx", frame).reason == "no such file"
