"""Recorded datasets: OPV2V folders (:mod:`.opv2v`, reader and writer) and CODD snippets (:mod:`.codd`).

Both readers yield :class:`~perception.datasets.scene.Frame` objects in the internal right-handed frame; what they
share (errors, the frame sequence, the dataset-root check) is in :mod:`.common`.
"""

from perception.datasets.codd import CODD
from perception.datasets.common import DatasetError, DatasetWarning, EpisodeSequence, count_points_in_boxes
from perception.datasets.opv2v import OPV2V, write_frame

__all__ = ["CODD", "OPV2V", "write_frame", "DatasetError", "DatasetWarning", "EpisodeSequence",
           "count_points_in_boxes"]
