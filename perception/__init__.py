"""Cooperative LiDAR perception: geometry, boxes, AP evaluation, the PointPillars detector with the fusion
models of the AdaFusion paper, scenes and dataset readers. Knows nothing of RL."""


def pretrained_names() -> list[str]:
    """Names of the shipped detector checkpoints, for ``CooperativeDetector.from_pretrained``."""
    from perception.pretrained import pretrained_names as names

    return names()
