"""The detector, a pipeline of small modules: pillars -> backbone -> (warp, stacking) -> fusion/ -> head, with
merging for late and early fusion; :mod:`.detector` assembles them (:class:`~.detector.CooperativeDetector`),
:mod:`.config` holds the presets, :mod:`.modes` which fusion names are single-vehicle modes, :mod:`.checkpoint`,
:mod:`.pretrained` and :mod:`.resolve` load weights."""
