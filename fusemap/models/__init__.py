"""The detection branches: 2D instance segmentation and 3D proposals, served through onnxruntime.

Inference needs numpy and onnxruntime (and open3d where the 3D branch uses it), never torch.
Our trained models are committed under ``fusemap/models/weights/`` with a model card beside each
(what it is, its numbers, the command that produced it and the file's SHA-256). Training and
export code lives in ``training/`` and in the export helpers, which import torch lazily.
"""

from __future__ import annotations

from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
