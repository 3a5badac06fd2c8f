"""Challenge submission writers: Argoverse 2 parquet, Argoverse 1 forecasting h5, nuScenes prediction JSON.

Every writer takes trajectories already in the global (scene/city) frame, checks the format's constraints,
normalises the probabilities of each prediction to sum to 1 and writes atomically (temporary file, then rename).
"""

from fim_predictor.submissions.av1 import read_av1_submission, write_av1_submission
from fim_predictor.submissions.av2 import AV2_COLUMNS, read_av2_submission, write_av2_submission
from fim_predictor.submissions.nuscenes import read_nuscenes_submission, write_nuscenes_submission

FORMATS = ("av2", "av1", "nuscenes")
"""Names of the submission formats (the ``--submission`` choices of ``evaluate``)."""

__all__ = [
    "AV2_COLUMNS",
    "FORMATS",
    "read_av1_submission",
    "read_av2_submission",
    "read_nuscenes_submission",
    "write_av1_submission",
    "write_av2_submission",
    "write_nuscenes_submission",
]
