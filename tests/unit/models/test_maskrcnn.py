"""Mask R-CNN: the export command, the ONNX adapter, the COCO → FuseMap class mapping.

The round trip builds a real (randomly initialised, seeded) torchvision maskrcnn_resnet50_fpn,
exports it through ``fusemap models export-maskrcnn`` at 320x240 and checks that onnxruntime
and torch agree on the same image. Nothing is downloaded (weights=None everywhere).
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from fusemap.types.classes import CLASS_LIST, OBJECT_CLASSES
from fusemap.cli import main
from fusemap.models.maskrcnn import (COCO_CATEGORIES, MaskRCNNModel, category_map,
                                     instances_from_detections, mapping_table, preprocess)
from fusemap.models.onnx_runtime import ModelError

torch = pytest.importorskip("torch")
torchvision = pytest.importorskip("torchvision")
torch.set_num_threads(1)

W, H = 320, 240
TORCH_KW = dict(weights=None, weights_backbone=None, min_size=H, max_size=W, box_score_thresh=0.0)
EXPORT_ARGS = ["--size", f"{W}x{H}", "--min-size", str(H), "--max-size", str(W), "--box-score-thresh", "0.0"]
# the v2 export's size (its point is the architecture, not the size): a quarter of the pixels,
# half the time; its detections still have masks
SW, SH = 160, 120
SMALL_KW = dict(TORCH_KW, min_size=SH, max_size=SW)
SMALL_ARGS = ["--size", f"{SW}x{SH}", "--min-size", str(SH), "--max-size", str(SW), "--box-score-thresh", "0.0"]
BG = CLASS_LIST.index("background")


def _image(h=H, w=W, seed=1):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _export(capsys, weights, out, *extra):
    rc = main(["models", "export-maskrcnn", "--weights", str(weights), "--out", str(out), *extra])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.fixture(scope="module")
def torch_model():
    torch.manual_seed(0)
    m = torchvision.models.detection.maskrcnn_resnet50_fpn(**TORCH_KW)
    # A random box regressor squeezes boxes to slivers a fraction of a pixel wide, with empty
    # masks; without it, proposals are the anchors and detections have real extents.
    with torch.no_grad():
        for layer in (m.rpn.head.bbox_pred, m.roi_heads.box_predictor.bbox_pred):
            layer.weight.zero_()
            layer.bias.zero_()
    return m.eval()


@pytest.fixture(scope="module")
def weights(torch_model, tmp_path_factory):
    p = tmp_path_factory.mktemp("weights") / "maskrcnn.pth"
    torch.save(torch_model.state_dict(), p)
    return p


@pytest.fixture(scope="module")
def exported(weights, tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx") / "maskrcnn.onnx"
    rc = main(["models", "export-maskrcnn", "--weights", str(weights), "--out", str(out), *EXPORT_ARGS])
    assert rc == 0 and out.is_file()
    return out


def _torch_predict(model, rgb):
    with torch.no_grad():
        o = model([torch.from_numpy(preprocess(rgb))])[0]
    return {k: v.numpy() for k, v in o.items()}


def _assert_match(ref, got, h, w):
    """onnxruntime's detections against torch's: same count; each matched by label, box (< 1 px)
    and score (< 1e-3), near-ties in score may swap places; masks agree on matched pairs."""
    boxes, labels, scores, masks = got
    n = len(ref["scores"])
    assert n > 0 and boxes.shape == ref["boxes"].shape and masks.shape == (n, 1, h, w)
    np.testing.assert_allclose(np.sort(scores), np.sort(ref["scores"]), atol=1e-3)
    used, pairs = set(), []
    for i in range(n):
        ok = ((ref["labels"] == labels[i]) & (np.abs(ref["boxes"] - boxes[i]).max(1) < 1.0)
              & (np.abs(ref["scores"] - scores[i]) < 1e-3))
        j = next((j for j in np.flatnonzero(ok) if j not in used), None)
        if j is not None:
            used.add(j)
            pairs.append((i, j))
    assert len(pairs) >= 0.95 * n  # the 100th place can go to another near-tied candidate
    i, j = np.array(pairs).T
    differ = (masks[i] > 0.5) != (ref["masks"][j] > 0.5)
    assert differ.mean() < 1e-3  # a few pixels along box edges
    assert (ref["masks"][j] > 0.5).any()


# --- the class mapping -------------------------------------------------------------------------

def test_coco_categories_are_torchvisions():
    meta = torchvision.models.detection.MaskRCNN_ResNet50_FPN_Weights.COCO_V1.meta["categories"]
    assert list(COCO_CATEGORIES) == list(meta) and len(COCO_CATEGORIES) == 91
    meta2 = torchvision.models.detection.MaskRCNN_ResNet50_FPN_V2_Weights.COCO_V1.meta["categories"]
    assert list(meta2) == list(meta)


def test_mapping_table_names_and_synonyms():
    table = {c: ours for _, c, ours in mapping_table()}
    for coco, ours in [("dining table", "table"), ("couch", "couch"), ("tv", "tv"),
                       ("potted plant", "potted plant"), ("cell phone", "cell phone"),
                       ("wine glass", "wine glass"), ("person", "person"), ("refrigerator", "refrigerator")]:
        assert table[coco] == ours
    for dropped in ["giraffe", "car", "bench", "remote", "vase", "N/A", "__background__"]:
        assert table[dropped] is None
    # every one of our 30 object classes has a COCO counterpart; nothing maps to background
    cmap = category_map()
    assert set(cmap[cmap >= 0]) == {CLASS_LIST.index(c) for c in OBJECT_CLASSES}
    assert BG not in set(cmap)


def test_instances_from_detections_maps_drops_and_thresholds():
    h, w = 20, 30
    cats = list(COCO_CATEGORIES)
    labels = np.array([cats.index(c) for c in ["dining table", "tv", "giraffe", "N/A", "cup", "chair", "bed"]])
    n = len(labels)
    masks = np.zeros((n, 1, h, w), np.float32)
    masks[:, 0, 2:8, 3:9] = 0.9
    masks[5] = 0.4  # chair: nothing above the mask threshold -> dropped
    boxes = np.tile(np.array([3, 2, 9, 8], np.float32), (n, 1))
    boxes[0] = [-5, -1, 40, 25]  # clipped to the image
    scores = np.array([0.9, 0.8, 0.95, 0.7, 0.6, 0.9, 0.3], np.float32)  # bed below 0.5
    inst = instances_from_detections(boxes, labels, scores, masks, h, w, model="m")
    assert [CLASS_LIST[i] for i in inst.labels] == ["table", "tv", "cup"]
    np.testing.assert_allclose(inst.scores, [0.9, 0.8, 0.6])
    np.testing.assert_allclose(inst.probs.sum(1), 1.0, atol=1e-6)
    np.testing.assert_allclose(inst.probs[:, BG], [0.1, 0.2, 0.4], atol=1e-6)
    assert inst.probs[0, CLASS_LIST.index("table")] == pytest.approx(0.9)
    assert inst.masks.dtype == bool and inst.masks.shape == (3, h, w) and inst.masks[0].sum() == 36
    np.testing.assert_allclose(inst.boxes[0], [0, 0, 30, 20])
    assert inst.probs.dtype == np.float32 and inst.boxes.dtype == np.float32 and inst.model == "m"
    # thresholds are honoured
    assert len(instances_from_detections(boxes, labels, scores, masks, h, w, score_threshold=0.0)) == 4
    assert len(instances_from_detections(boxes, labels, scores, masks, h, w, mask_threshold=0.95)) == 0


def test_instances_from_detections_empty_and_out_of_range():
    e = instances_from_detections(np.zeros((0, 4)), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 1, 5, 7)), 5, 7)
    assert len(e) == 0 and e.masks.shape == (0, 5, 7) and e.probs.shape == (0, len(CLASS_LIST))
    # a label past the category list (a head bigger than the list) is dropped, not an IndexError
    got = instances_from_detections(np.array([[0, 0, 3, 3]]), np.array([200]), np.array([0.9]),
                                    np.ones((1, 1, 5, 7)), 5, 7)
    assert len(got) == 0
    with pytest.raises(ValueError, match="inconsistent"):
        instances_from_detections(np.zeros((2, 4)), np.zeros(1), np.zeros(2), np.zeros((2, 1, 5, 7)), 5, 7)


def test_preprocess_checks_input():
    x = preprocess(np.full((4, 6, 3), 255, np.uint8))
    assert x.shape == (3, 4, 6) and x.dtype == np.float32 and x.max() == 1.0
    with pytest.raises(ValueError, match="uint8"):
        preprocess(np.zeros((4, 6, 3), np.float32))
    with pytest.raises(ValueError, match="3 channels"):
        preprocess(np.zeros((4, 6, 4), np.uint8))
    with pytest.raises(ValueError, match=r"shape \(H, W, 3\)"):
        preprocess(np.zeros((4, 6), np.uint8))
    with pytest.raises(ValueError, match="numpy array"):
        preprocess([[1, 2, 3]])


# --- model files -------------------------------------------------------------------------------

def test_model_file_errors(tmp_path):
    with pytest.raises(ModelError, match="no such model file"):
        MaskRCNNModel(tmp_path / "missing.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model at all")
    with pytest.raises(ModelError, match="not a loadable ONNX model"):
        MaskRCNNModel(junk)
    import onnx
    from onnx import TensorProto, helper

    def tiny(name, in_name, shape, out_names):
        nodes = [helper.make_node("Identity", [in_name], [o]) for o in out_names]
        g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info(in_name, TensorProto.FLOAT, shape)],
                              [helper.make_tensor_value_info(o, TensorProto.FLOAT, shape) for o in out_names])
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
        m.ir_version = 8
        onnx.save(m, tmp_path / name)
        return tmp_path / name

    with pytest.raises(ModelError, match="wrong kind of model"):
        MaskRCNNModel(tiny("other.onnx", "x", [1, 3, 8, 8], ["y"]))
    with pytest.raises(ModelError, match="missing"):
        MaskRCNNModel(tiny("seg.onnx", "images", [3, 8, 8], ["boxes", "logits"]))
    with pytest.raises(ValueError, match="score_threshold"):
        MaskRCNNModel(tiny("x.onnx", "images", [3, 8, 8], ["boxes"]), score_threshold=1.5)


# --- the export command: errors ----------------------------------------------------------------

def _one_line(err):
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_export_missing_weights(tmp_path, capsys):
    rc, out, err = _export(capsys, tmp_path / "nope.pth", tmp_path / "m.onnx")
    assert rc == 2 and "no such weights file" in _one_line(err) and not out
    assert not (tmp_path / "m.onnx").exists()


def test_export_garbage_file(tmp_path, capsys):
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"\x00garbage" * 100)
    rc, _, err = _export(capsys, junk, tmp_path / "m.onnx")
    assert rc == 2 and "not a PyTorch state dict" in _one_line(err)
    torch.save([1, 2, 3], tmp_path / "list.pth")
    rc, _, err = _export(capsys, tmp_path / "list.pth", tmp_path / "m.onnx")
    assert rc == 2 and "not a PyTorch state dict" in _one_line(err)
    rc, _, err = _export(capsys, junk, tmp_path / "m.onnx", "--size", "big")
    assert rc == 2 and "WIDTHxHEIGHT" in _one_line(err)


def test_export_wrong_architecture(tmp_path, capsys, weights):
    torch.manual_seed(0)
    faster = torchvision.models.detection.fasterrcnn_resnet50_fpn(weights=None, weights_backbone=None)
    torch.save(faster.state_dict(), tmp_path / "faster.pth")
    del faster
    rc, _, err = _export(capsys, tmp_path / "faster.pth", tmp_path / "m.onnx")
    line = _one_line(err)
    assert rc == 2 and "not a maskrcnn_resnet50_fpn state dict" in line and "missing keys" in line
    assert "roi_heads.mask_head" in line
    # v1 weights given as v2: named, with the fix
    rc, _, err = _export(capsys, weights, tmp_path / "m.onnx", "--v2")
    line = _one_line(err)
    assert rc == 2 and "maskrcnn_resnet50_fpn_v2" in line and "drop --v2" in line
    # a fine-tuned head: the class count is named
    torch.manual_seed(0)
    small = torchvision.models.detection.maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=5)
    torch.save({"model": small.state_dict(), "epoch": 3}, tmp_path / "ckpt.pth")
    del small
    rc, _, err = _export(capsys, tmp_path / "ckpt.pth", tmp_path / "m.onnx")
    assert rc == 2 and "--num-classes 5" in _one_line(err)
    rc, _, err = _export(capsys, tmp_path / "ckpt.pth", tmp_path / "m.onnx", "--num-classes", "5")
    assert rc == 2 and "--categories" in _one_line(err)
    assert not (tmp_path / "m.onnx").exists()


def test_checkpoint_dict_is_accepted(tmp_path):
    from training.export_maskrcnn import load_state_dict

    t = torch.zeros(2)
    torch.save({"model": {"module.a": t}, "optimizer": {}, "epoch": 1}, tmp_path / "c.pth")
    assert list(load_state_dict(tmp_path / "c.pth")) == ["a"]
    torch.save({"a": t, "b": t}, tmp_path / "s.pth")
    assert sorted(load_state_dict(tmp_path / "s.pth")) == ["a", "b"]
    # torchvision's reference scripts store their argparse.Namespace beside the model
    import argparse

    torch.save({"model": {"a": t}, "args": argparse.Namespace(lr=0.02), "epoch": 25}, tmp_path / "ref.pth")
    assert list(load_state_dict(tmp_path / "ref.pth")) == ["a"]


class _Custom:
    pass


def test_checkpoint_with_other_objects_is_refused(tmp_path, capsys):
    torch.save({"model": {"a": torch.zeros(1)}, "thing": _Custom()}, tmp_path / "obj.pth")
    rc, _, err = _export(capsys, tmp_path / "obj.pth", tmp_path / "m.onnx")
    line = _one_line(err)
    assert rc == 2 and "besides tensors" in line and "weights_only=False" in line


def test_runtime_never_imports_torch():
    code = ("import sys, fusemap.models.maskrcnn, training.export_maskrcnn, "
            "fusemap.cli.models; "
            "assert 'torch' not in sys.modules and 'torchvision' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


# --- the export round trip ---------------------------------------------------------------------

@pytest.mark.slow
def test_export_round_trip_matches_torch(exported, torch_model):
    import onnxruntime as ort

    from fusemap.models.onnx_runtime import load_session

    meta = ort.InferenceSession(str(exported), providers=["CPUExecutionProvider"]).get_modelmeta()
    props = meta.custom_metadata_map
    assert props["fusemap.architecture"] == "maskrcnn_resnet50_fpn"
    assert json.loads(props["fusemap.categories"]) == list(COCO_CATEGORIES)
    session = load_session(exported, 1, inputs={"images": 3})
    for h, w, seed in [(H, W, 1), (200, 280, 2)]:  # the traced size, and another (dynamic axes)
        rgb = _image(h, w, seed)
        ref = _torch_predict(torch_model, rgb)
        got = session.run(["boxes", "labels", "scores", "masks"], {"images": preprocess(rgb)})
        _assert_match(ref, got, h, w)


@pytest.mark.slow
def test_adapter_on_export(exported, torch_model):
    model = MaskRCNNModel(exported, threads=1, score_threshold=0.0)
    assert model.categories == COCO_CATEGORIES and model.input_size is None
    rgb = _image()
    inst = model.predict(rgb, depth=np.ones((H, W), np.float32))
    ref = _torch_predict(torch_model, rgb)
    cmap = category_map()
    expect = [CLASS_LIST[cmap[lab]] for lab, m in zip(ref["labels"], ref["masks"])
              if cmap[lab] >= 0 and (m > 0.5).any()]
    assert len(ref["labels"]) > len(expect) > 0  # a random head: some mapped, some dropped
    assert [CLASS_LIST[i] for i in inst.labels] == expect
    assert inst.masks.shape == (len(expect), H, W) and inst.masks.dtype == bool
    np.testing.assert_allclose(inst.probs.sum(1), 1.0, atol=1e-5)
    assert inst.seconds > 0 and inst.model.startswith("maskrcnn_resnet50_fpn:")
    # a score threshold keeps the same detections' upper part
    t = float(np.median(inst.scores))
    top = MaskRCNNModel(exported, score_threshold=t).predict(rgb)
    assert 0 < len(top) < len(inst) and (top.scores >= t).all()
    np.testing.assert_array_equal(top.labels, inst.labels[inst.scores >= t])
    with pytest.raises(ValueError, match="3 channels"):
        model.predict(np.zeros((H, W, 4), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        model.predict(rgb.astype(np.float32))


@pytest.mark.slow
def test_export_with_nothing_detected(weights, tmp_path, capsys):
    """A graph that detects nothing (threshold 1.0) runs under onnxruntime and gives empty output."""
    out = tmp_path / "none.onnx"
    args = [a if a != "0.0" else "1.0" for a in EXPORT_ARGS]
    rc, stdout, err = _export(capsys, weights, out, *args)
    assert rc == 0 and stdout.strip() == str(out) and out.is_file()
    inst = MaskRCNNModel(out, score_threshold=0.0).predict(_image())
    assert len(inst) == 0 and inst.masks.shape == (0, H, W) and inst.probs.shape == (0, len(CLASS_LIST))


@pytest.mark.slow
def test_export_v2_round_trip(tmp_path, capsys):
    """maskrcnn_resnet50_fpn_v2, from a checkpoint dict ({'model': state_dict}): torch and
    onnxruntime agree; the adapter names the architecture."""
    torch.manual_seed(0)
    m = torchvision.models.detection.maskrcnn_resnet50_fpn_v2(**SMALL_KW)
    with torch.no_grad():
        for layer in (m.rpn.head.bbox_pred, m.roi_heads.box_predictor.bbox_pred):
            layer.weight.zero_()
            layer.bias.zero_()
    m.eval()
    torch.save({"model": m.state_dict(), "epoch": 26}, tmp_path / "v2.pth")
    out = tmp_path / "v2.onnx"
    rc, stdout, err = _export(capsys, tmp_path / "v2.pth", out, "--v2", *SMALL_ARGS)
    assert rc == 0 and stdout.strip() == str(out), err
    rgb = _image(SH, SW, seed=3)
    ref = _torch_predict(m, rgb)
    model = MaskRCNNModel(out, score_threshold=0.0)
    got = model.session.run(["boxes", "labels", "scores", "masks"], {"images": preprocess(rgb)})
    _assert_match(ref, got, SH, SW)
    assert model.architecture == "maskrcnn_resnet50_fpn_v2"


def test_fusemap_models_identify_names_a_mask_rcnn_export_and_its_classes(exported, capsys):
    assert main(["models", "identify", str(exported)]) == 0
    text = capsys.readouterr().out
    assert "kind      maskrcnn (2D branch)" in text and "fits      yes: a 320x240 frame gave" in text
    assert "classes   80 categories, 30 mapped onto ours (30 of our 30 covered); the rest are dropped" in text
    assert main(["models", "identify", str(exported), "--json"]) == 0
    ident = json.loads(capsys.readouterr().out)
    assert ident["kind"] == "maskrcnn" and ident["fits"] and ident["branch"] == "2d"
    c = ident["classes"]
    assert c["count"] == 80 and c["mapped"] == 30 and len(c["ours_covered"]) == 30 and c["ours_missing"] == []
    assert "giraffe" in c["dropped"] and "dining table" not in c["dropped"] and c["score_threshold"] == 0.5
    assert ident["settings"] == f"FUSEMAP_DETECTOR2D_MODEL=maskrcnn FUSEMAP_DETECTOR2D_MODEL_PATH={exported}"
