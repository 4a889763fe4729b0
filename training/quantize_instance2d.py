"""The 2D model in INT8: onnxruntime's static quantisation (QDQ) of the committed instance2d.onnx.

    .venv/bin/python -m training.quantize_instance2d [--model fusemap/models/weights/instance2d.onnx]
                                                     [--out fusemap/models/weights/instance2d_int8.onnx]

Weights INT8 per output channel, activations UINT8, calibrated (min-max) on 60 frames of the
train split (its first six scenes, day and night, every 6th frame of a 30-frame loop at 320x240:
deterministic). Only the network's body is quantised: the encoder's stages (``s4``, ``s8``,
``s16``), the lateral and merge convolutions (``l*``, ``m*``, ``p4``); its first convolution,
which reads the raw colour and depth, and the output heads stay in float, since quantising them
too cost 0.02-0.03 mask AP50 on validation (docs/benchmarks.md "The models"). The model's metadata
(class list, thresholds) is kept. Load it as the 2D model with
``FUSEMAP_DETECTOR2D_MODEL_PATH=fusemap/models/weights/instance2d_int8.onnx``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import onnx
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

from fusemap.models.instance2d import DEFAULT_MODEL, INPUT_NAME, prepare_input
from fusemap.sim.dataset import split_scenes
from fusemap.sim.world import World

BODY = ("/net/s4", "/net/s8", "/net/s16", "/net/l", "/net/m", "/net/p4")   # the convolutions quantised
CALIBRATION_SCENES = 6
LOOP_FRAMES, EVERY = 30, 6


def calibration_inputs(size=(320, 240)) -> list:
    """The network inputs the quantisation is calibrated on (train split, day and night)."""
    out = []
    for scene in split_scenes("train")[:CALIBRATION_SCENES]:
        for time_of_day in ("day", "night"):
            for i, f in enumerate(World.build(scene, 0, time_of_day).frames(LOOP_FRAMES, *size)):
                if i % EVERY == 0:
                    out.append(prepare_input(f.rgb, f.depth))
    return out


class _Inputs(CalibrationDataReader):
    def __init__(self, inputs: list):
        self._it = iter(inputs)

    def get_next(self):
        x = next(self._it, None)
        return None if x is None else {INPUT_NAME: x}


def quantize(model: Path, out: Path, inputs: list | None = None) -> Path:
    """Write the INT8 model of ``model`` to ``out``, calibrated on ``inputs`` (network inputs;
    default :func:`calibration_inputs`)."""
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(model), str(prepared))
        body = [n.name for n in onnx.load(str(prepared)).graph.node
                if n.op_type == "Conv" and n.name.startswith(BODY)]
        quantize_static(str(prepared), str(out), _Inputs(calibration_inputs() if inputs is None else inputs), quant_format=QuantFormat.QDQ,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True,
                        nodes_to_quantize=body, op_types_to_quantize=["Conv"])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=Path(DEFAULT_MODEL))
    ap.add_argument("--out", type=Path, default=Path(DEFAULT_MODEL).with_name("instance2d_int8.onnx"))
    args = ap.parse_args(argv)
    quantize(args.model, args.out)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
