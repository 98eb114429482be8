"""Names and numbers every layer shares: the click choices of the CLI, the models, the
dataset's rate. No imports beyond the standard library, so ``dvse --help`` stays fast;
one owner for each (the layers import from here, never copy).
"""

from __future__ import annotations

RATE = 50  # Hz: the per-second inputs resample the IMU to this (model.features)
WINDOW_S = 10  # seconds per training window

GRAVITY = 9.80665  # m/s^2, standard gravity: the one value every layer uses
MAX_SPEED_MPS = 70.0  # a GNSS speed above it is refused (pipeline.validate); an estimate is
#   clamped to [0, MAX_SPEED_MPS] (model.streaming)

# the outage protocol's defaults (model.outage.OutageProtocol, dvse evaluate's options)
OUTAGE_HORIZONS_S = (30, 60)  # seconds of IMU only
MIN_CONTEXT_S = 30  # seconds of IMU + GNSS a window needs before the outage
MAX_CONTEXT_S = 120  # seconds of context a model gets, at most

# the estimators every evaluation scores beside the model, on the same windows (their
# names in the lake's results table, the reports and the SQL): holding the last GNSS
# speed, and the integration of the true vehicle-frame acceleration where it is known
CONSTANT = "constant_speed"
TRUE_POSE = "true_pose_integration"

SIM_FORMATS = ("canonical", "gnsslogger", "sensorlogger", "mixed")  # dvse simulate --format
SPLIT_KINDS = ("trajectory", "traditional", "device", "driver")  # dvse splits --kind
MODEL_NAMES = ("dvse", "physics", "deeptrack", "vetorch", "aiimu", "deepvip")  # dvse train
SUITES = ("accuracy", "networks", "ablations", "generalization", "mix")  # dvse benchmark
LAKE_TABLES = (  # the lake's Delta tables (pipeline.lake.SCHEMAS), dvse lake --table
    "uploads",
    "trajectories",
    "imu",
    "gnss",
    "tracks",
    "quarantine",
    "splits",
    "results",
    "window_errors",
)
FLOW_NAMES = (
    "ingest",
    "lake-maintenance",
    "build-dataset",
    "train",
    "evaluate",
    "benchmark",
    "nightly",
)
