"""Scoring detections as the field reports them: AP and per-frame quality (:mod:`.metrics`), AP of detectors on
recordings (``python -m perception.evaluation.evaluate``), plots, and the paper's Table 1 parameter counts
(``python -m perception.evaluation.param_counts``)."""
