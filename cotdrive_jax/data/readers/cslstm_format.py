"""CS-LSTM `.mat` files (TrainSet.mat / ValSet.mat / TestSet.mat): the format's numbers.

The format is the one written by `preprocess_data.m` of nachiket92/conv-social-pooling
and read by its `utils.ngsimDataset` (also used by STDAN, HLTP and others):

* `traj`: one row per sample, 47 columns: [datasetId, vehicleId, frameNumber, localX,
  localY, laneId, lateralManeuver (1 keep, 2 left, 3 right), longitudinalManeuver
  (1 normal, 2 braking), then 39 grid cells of neighbour vehicle ids, 0 = empty]. The
  grid is 13 longitudinal cells of 15 ft times 3 lanes: cells 1-13 the left lane
  (lane - 1), 14-26 the same lane, 27-39 the right lane (lane + 1); cell =
  base + round((dy + 90) / 15) for |dy| < 90 ft, dy = neighbour localY - own localY.
* `tracks`: a cell array (num_datasets x max_vehicle_id); `tracks{ds, veh}` is the
  3 x T matrix [frame; localX; localY] of that vehicle's whole track, empty where the
  vehicle is absent (or in another split). Loaders index `T[dsId-1][vehId-1]`.
* Units: feet, 10 Hz frames. localY is longitudinal (along travel), localX lateral,
  growing to the driver's right; lane ids grow to the right.
"""

from __future__ import annotations

from cotdrive_jax.data.tasks import SPLITS

FT = 0.3048
RATE = 10.0
SPLIT_FILES = {"train": "TrainSet.mat", "val": "ValSet.mat", "test": "TestSet.mat"}
ID_MAP = "cslstm_ids.json"
TRAJ_COLUMNS = (["datasetId", "vehicleId", "frameNumber", "localX", "localY", "laneId",
                 "lateralManeuver", "longitudinalManeuver"]
                + [f"grid{i}" for i in range(1, 40)])
LAT_WINDOW = 40  # frames either side for the lateral label
LON_HIST, LON_FUT = 30, 50  # frames for vHist / vFut
BRAKE_RATIO = 0.8
GRID_RANGE, CELL = 90.0, 15.0  # feet
MIN_HISTORY = 30  # the 31st frame of the track must be <= t
MAX_DATASET_ID, MAX_VEHICLE_ID = 1000, 100000
# Units / time-step plausibility of the stored tracks: median speed of the moving
# samples (position differences, frames at 10 Hz), in feet per second.
SPEED_RANGE_FTPS = (15.0, 150.0)
MOVING_FTPS = 1.0  # samples slower than this (standing vehicles) are left out
MIN_PAIRS_FOR_UNITS = 10
assert tuple(SPLIT_FILES) == SPLITS  # the `split` column indexes tasks.SPLITS
