"""The 2D branch: the committed instance-segmentation ONNX model, its wrapper and its errors."""

import numpy as np
import pytest

from fusemap.types.classes import CLASS_IDS, CLASS_LIST
from fusemap.eval.mask_ap import gt_from_frame, mask_iou
from fusemap.models.instance2d import DEFAULT_MODEL, Instance2DModel, InputError, postprocess
from fusemap.models.onnx_runtime import ModelError

BG = CLASS_IDS["background"]

# Measured on office:5 by day (seed 0, trajectory frames 0, 40, 80, 120, 160 at 320x240) with the
# committed model: 14 of the 31 ground-truth instances matched (class right, mask IoU >= 0.5).
MIN_MATCHED = 8


@pytest.fixture(scope="module")
def model():
    return Instance2DModel()


@pytest.fixture(scope="module")
def office5_frames():
    from fusemap.sim.world import World

    world = World.build("office:5", 0, "day")
    poses, _ = world.trajectory()
    out = []
    for i in (0, 40, 80, 120, 160):
        r = world.render(poses[i % len(poses)], 320, 240, i % len(poses))
        out.append(r)
    return out


def test_detects_objects_on_a_test_split_frame(model, office5_frames):
    matched = 0
    for r in office5_frames:
        det = model.predict(r.rgb, r.depth)
        gm, gl = gt_from_frame(r.instance, r.semantic, BG, 20)
        if not len(det) or not len(gm):
            continue
        iou = mask_iou(det.masks, gm)
        same = det.labels[:, None] == gl[None, :]
        # each ground truth counted once: matched by a detection of its class with mask IoU >= 0.5
        matched += int(((iou >= 0.5) & same).any(axis=0).sum())
    assert matched >= MIN_MATCHED


def test_output_contract(model, office5_frames):
    r = office5_frames[0]
    det = model.predict(r.rgb, r.depth)
    n = len(det)
    assert n == 4                                     # what the committed model finds in this frame (every run)
    assert det.masks.shape == (n, 240, 320) and det.masks.dtype == bool
    assert det.boxes.shape == (n, 4) and det.boxes.dtype == np.float32
    assert det.probs.shape == (n, len(CLASS_LIST)) and det.probs.dtype == np.float32
    np.testing.assert_allclose(det.probs.sum(axis=1), 1.0, atol=1e-5)
    assert ((det.scores >= 0) & (det.scores <= 1)).all()
    assert (np.diff(det.scores) <= 0).all()
    assert det.class_list == CLASS_LIST
    assert det.masks.sum(axis=(1, 2)).min() >= 20
    for m, b in zip(det.masks, det.boxes):
        ys, xs = np.nonzero(m)
        assert b.tolist() == [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
    # masks do not overlap: each pixel belongs to one instance
    assert det.masks.sum(axis=0).max() <= 1
    assert det.seconds > 0                            # a timing: only its sign is certain


def test_uint16_depth_and_nan_depth(model, office5_frames):
    r = office5_frames[1]
    a = model.predict(r.rgb, r.depth)
    mm = np.round(np.nan_to_num(r.depth) * 1000).astype(np.uint16)
    b = model.predict(r.rgb, mm)
    assert abs(len(a) - len(b)) <= 1
    d = r.depth.copy()
    d[:20] = np.nan
    c = model.predict(r.rgb, d)
    assert c.masks.shape[1:] == (240, 320)


def test_sizes_not_multiple_of_16_are_padded(model, office5_frames):
    r = office5_frames[0]
    det = model.predict(np.ascontiguousarray(r.rgb[:230, :310]), np.ascontiguousarray(r.depth[:230, :310]))
    assert det.masks.shape[1:] == (230, 310)


@pytest.mark.parametrize("kind", ["black", "wall"])
def test_empty_scene_gives_empty_output(model, kind):
    if kind == "black":
        rgb = np.zeros((240, 320, 3), np.uint8)
        depth = np.zeros((240, 320), np.float32)
    else:                                   # a bare, evenly lit wall 2 m in front of the camera
        rgb = np.full((240, 320, 3), (200, 196, 188), np.uint8)
        depth = np.full((240, 320), 2.0, np.float32)
    det = model.predict(rgb, depth)
    assert len(det) == 0
    assert det.masks.shape == (0, 240, 320) and det.probs.shape == (0, len(CLASS_LIST))


def test_bad_inputs_are_named(model):
    rgb = np.zeros((240, 320, 3), np.uint8)
    depth = np.zeros((240, 320), np.float32)
    with pytest.raises(InputError, match="uint8"):
        model.predict(rgb.astype(np.float32), depth)
    with pytest.raises(InputError, match="3 channels"):
        model.predict(np.zeros((240, 320, 4), np.uint8), depth)
    with pytest.raises(InputError, match="3 channels"):
        model.predict(np.zeros((240, 320), np.uint8), depth)
    with pytest.raises(InputError, match="numpy array"):
        model.predict(rgb.tolist(), depth)
    with pytest.raises(InputError, match="too small"):
        model.predict(np.zeros((16, 16, 3), np.uint8), np.zeros((16, 16), np.float32))
    with pytest.raises(InputError, match="depth is required"):
        model.predict(rgb)
    with pytest.raises(InputError, match="must match"):
        model.predict(rgb, np.zeros((120, 160), np.float32))
    with pytest.raises(InputError, match="uint16 millimetres"):
        model.predict(rgb, np.zeros((240, 320), np.int32))


def test_missing_model_file(tmp_path):
    with pytest.raises(ModelError, match="no such model file"):
        Instance2DModel(tmp_path / "nope.onnx")


def test_not_an_onnx_file(tmp_path):
    p = tmp_path / "model.onnx"
    p.write_text("this is not a model\n")
    with pytest.raises(ModelError, match="not a loadable ONNX model"):
        Instance2DModel(p)


def _tiny_onnx(path, input_name, rank, outputs=("y",)):
    import onnx
    from onnx import TensorProto, helper

    shape = [1] * rank
    x = helper.make_tensor_value_info(input_name, TensorProto.FLOAT, shape)
    ys = [helper.make_tensor_value_info(o, TensorProto.FLOAT, shape) for o in outputs]
    nodes = [helper.make_node("Identity", [input_name], [o]) for o in outputs]
    g = helper.make_graph(nodes, "tiny", [x], ys)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, str(path))


def test_onnx_of_the_wrong_kind(tmp_path):
    p = tmp_path / "wrong.onnx"
    _tiny_onnx(p, "points", 3)
    with pytest.raises(ModelError, match="wrong kind of model.*'image'"):
        Instance2DModel(p)
    q = tmp_path / "wrong_rank.onnx"
    _tiny_onnx(q, "image", 3)
    with pytest.raises(ModelError, match="rank 3, expected 4"):
        Instance2DModel(q)
    r = tmp_path / "wrong_outputs.onnx"
    _tiny_onnx(r, "image", 4, outputs=("boxes", "scores"))
    with pytest.raises(ModelError, match="wrong kind of model: outputs"):
        Instance2DModel(r)


def test_committed_model_is_small():
    assert DEFAULT_MODEL.stat().st_size <= 20 * 2 ** 20


# --- post-processing on hand-made network outputs ------------------------------------------

def _outputs(H=40, W=48):
    C = len(CLASS_LIST)
    prob = np.zeros((C, H // 4, W // 4), np.float32)
    prob[BG] = 1.0
    fg = np.full((H, W), -5.0, np.float32)
    heat = np.zeros((H // 4, W // 4), np.float32)
    off = np.zeros((2, H, W), np.float32)
    return prob, fg, heat, off


def _blob(prob, fg, heat, off, y0, y1, x0, x1, cls, peak=0.9):
    fg[y0:y1, x0:x1] = 5.0
    prob[:, y0 // 4:(y1 + 3) // 4, x0 // 4:(x1 + 3) // 4] = 0
    prob[cls, y0 // 4:(y1 + 3) // 4, x0 // 4:(x1 + 3) // 4] = 0.8
    prob[BG, y0 // 4:(y1 + 3) // 4, x0 // 4:(x1 + 3) // 4] = 0.2
    cy, cx = (y0 + y1) // 2, (x0 + x1) // 2
    iy, ix = cy // 4, cx // 4
    heat[iy, ix] = peak
    yy, xx = np.mgrid[y0:y1, x0:x1]
    centre = ((iy + 0.5) * 4 - 0.5, (ix + 0.5) * 4 - 0.5)
    off[0, y0:y1, x0:x1] = centre[0] - yy
    off[1, y0:y1, x0:x1] = centre[1] - xx


def test_postprocess_two_touching_instances_split_by_offsets():
    prob, fg, heat, off = _outputs()
    _blob(prob, fg, heat, off, 8, 24, 4, 20, CLASS_IDS["cup"])
    _blob(prob, fg, heat, off, 8, 24, 20, 40, CLASS_IDS["bowl"], peak=0.7)
    det = postprocess(prob, fg, heat, off, center_threshold=0.2)
    assert len(det) == 2
    assert det.labels.tolist() == [CLASS_IDS["cup"], CLASS_IDS["bowl"]]
    assert det.boxes.tolist() == [[4, 8, 20, 24], [20, 8, 40, 24]]
    assert det.masks[0].sum() == 16 * 16 and det.masks[1].sum() == 16 * 20
    np.testing.assert_allclose(det.probs.sum(axis=1), 1.0, atol=1e-6)
    assert det.scores[0] == pytest.approx(np.sqrt(0.9 * 0.8), abs=1e-5)


def test_postprocess_drops_tiny_and_weak_instances():
    prob, fg, heat, off = _outputs(96, 128)
    _blob(prob, fg, heat, off, 4, 8, 4, 8, CLASS_IDS["fork"])          # 16 px < 20
    _blob(prob, fg, heat, off, 60, 90, 80, 120, CLASS_IDS["book"], peak=0.1)   # below the threshold
    # the book's pixels vote for its own (missed) centre, > 64 px from the fork's: left out
    assert len(postprocess(prob, fg, heat, off, center_threshold=0.2)) == 0
    det = postprocess(prob, fg, heat, off, center_threshold=0.05)
    assert len(det) == 1 and det.labels.tolist() == [CLASS_IDS["book"]] and det.masks[0].sum() == 30 * 40


def test_postprocess_no_foreground_is_empty():
    prob, fg, heat, off = _outputs()
    heat[3, 3] = 0.9
    det = postprocess(prob, fg, heat, off)
    assert len(det) == 0 and det.masks.shape == (0, 40, 48)


def test_cli_eval_2d_missing_model(tmp_path, capsys):
    from fusemap.cli import main

    assert main(["models", "eval-2d", "--model", str(tmp_path / "none.onnx")]) == 2
    assert "no such model file" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_eval_2d_json(capsys):
    import json

    from fusemap.cli import main

    assert main(["models", "eval-2d", "--split", "val", "--frames-per-scene", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    for t in ("day", "night"):
        assert 0 <= res[t]["AP50"] <= 1 and res[t]["AP50:95"] <= res[t]["AP50"]
        assert set(res[t]["small"]) >= {"AP50", "AP50:95"}
    assert res["ms_per_frame"] > 0 and res["split"] == "val"


def test_the_int8_model_made_from_the_committed_one_finds_what_it_finds(tmp_path):
    """training/quantize_instance2d.py on the committed model (calibrated here on four frames):
    onnxruntime runs the INT8 file as the 2D model, its metadata kept, and it finds the same
    objects on a frame as the float model, as masks that mostly overlap."""
    from fusemap.models.instance2d import prepare_input
    from fusemap.sim.world import World
    from training.quantize_instance2d import quantize   # lazy: training's requirements

    frames = list(World.build("office:1", 0, "day").frames(4, 160, 120))
    out = quantize(DEFAULT_MODEL, tmp_path / "int8.onnx", [prepare_input(f.rgb, f.depth) for f in frames])
    assert out.stat().st_size < 0.5 * DEFAULT_MODEL.stat().st_size          # INT8 weights in the body
    fp32, int8 = Instance2DModel(DEFAULT_MODEL), Instance2DModel(out)
    assert (int8.class_list, int8.center_threshold, int8.min_pixels) == \
        (fp32.class_list, fp32.center_threshold, fp32.min_pixels)
    a, b = fp32.predict(frames[1].rgb, frames[1].depth), int8.predict(frames[1].rgb, frames[1].depth)
    assert len(a) >= 3 and abs(len(a) - len(b)) <= max(1, len(a) // 4), (len(a), len(b))
    # each float instance's best INT8 match by mask IoU, over the float instances
    inter = np.einsum("ahw,bhw->ab", a.masks.astype(np.float32), b.masks.astype(np.float32))
    union = a.masks.sum((1, 2))[:, None] + b.masks.sum((1, 2))[None, :] - inter
    assert np.median((inter / np.maximum(union, 1)).max(1)) > 0.7
