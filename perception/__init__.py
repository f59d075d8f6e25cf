"""Cooperative LiDAR perception: the PointPillars detector with the fusion models of the AdaFusion paper, its
data (scenes, dataset readers, training samples), its training and its evaluation (AP). Knows nothing of RL.

    perception/utils/       argument checks, geometry, boxes (IoU, NMS), atomic writes
    perception/models/      the detector's parts, fusion/ (one module per model), presets, checkpoints
    perception/datasets/    Frame / CAV / Objects, the OPV2V and CODD readers, recordings, training samples
    perception/training/    loss, the training loop (python -m perception.training.train), DDP, packing
    perception/evaluation/  AP (APEvaluator), python -m perception.evaluation.evaluate, plots, parameter counts

The names below are the public API; each is loaded when first used (``import perception`` loads no torch).
"""

from __future__ import annotations

from perception.utils.public import lazy_exports

# Public name -> the module that defines it.
_PUBLIC = {
    "CooperativeDetector": "perception.models.detector",
    "DetectorConfig": "perception.models.config",
    "load_preset": "perception.models.config",
    "preset_names": "perception.models.config",
    "Detections": "perception.models.head",
    "Request": "perception.models.structures",
    "resolve_detector": "perception.models.resolve",
    "pretrained_names": "perception.models.pretrained",
    "fusion_names": "perception.models.fusion.registry",
    "Frame": "perception.datasets.scene",
    "CAV": "perception.datasets.scene",
    "Objects": "perception.datasets.scene",
    "OPV2V": "perception.datasets.opv2v",
    "CODD": "perception.datasets.codd",
    "open_recording": "perception.datasets.recordings",
    "APEvaluator": "perception.evaluation.metrics",
}

__all__ = sorted(_PUBLIC)


__getattr__, __dir__ = lazy_exports(__name__, _PUBLIC, globals())
