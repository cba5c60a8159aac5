"""The on-disk dataset format: field names, dtypes, shapes, compression and the schema version.

docs/data.md describes every field; this module is the single source the writer, the
validator and the readers share. Bump ``SCHEMA_VERSION`` whenever a reader of the old
version could misread a new file.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# 2: episodes/sources and episodes/drivers (who drove: an IDM level or a named person); driver
# parameters are NaN for episodes no IDM driver drove. Version-1 shards are read as all-IDM.
SCHEMA_VERSION = 2
FORMAT_NAME = "fusiondrive-dataset"
MANIFEST_NAME = "manifest.json"
COLLECTION_SPEC_NAME = "collection.json"  # written first; lets a re-run recognise its own directory
SHARD_PATTERN = "unit-{:05d}.h5"
SHARD_GLOB = "unit-*.h5"
TMP_SUFFIX = ".tmp"

OBS_GROUP = "observations"
FINAL_OBS_GROUP = "final_observations"
EPISODES_GROUP = "episodes"

# Observation dtypes per modality; shapes come from the data (recorded in the manifest).
OBS_DTYPES: dict[str, np.dtype] = {
    "state": np.dtype(np.float32),
    "lidar": np.dtype(np.float32),
    "leader": np.dtype(np.float32),
    "traffic": np.dtype(np.float32),
    "route": np.dtype(np.float32),
    "bev": np.dtype(np.uint8),
}


@dataclass(frozen=True)
class FieldSpec:
    dtype: np.dtype
    shape: tuple[int, ...] = ()  # per-row shape


# One row per environment step, time-contiguous, episodes back to back.
STEP_FIELDS: dict[str, FieldSpec] = {
    "actions": FieldSpec(np.dtype(np.float32), (2,)),
    "rewards": FieldSpec(np.dtype(np.float32)),
    "costs": FieldSpec(np.dtype(np.float32)),
    "cost_collision": FieldSpec(np.dtype(np.float32)),
    "cost_out_of_road": FieldSpec(np.dtype(np.float32)),
    "cost_overspeed": FieldSpec(np.dtype(np.float32)),
    "terminals": FieldSpec(np.dtype(bool)),
    "timeouts": FieldSpec(np.dtype(bool)),
    "speed_kph": FieldSpec(np.dtype(np.float32)),
}

# DriverSpec fields other than ``level`` (the contract's IDM parameters).
DRIVER_PARAM_FIELDS: dict[str, FieldSpec] = {
    "target_speed_kph": FieldSpec(np.dtype(np.float64)),
    "acc_factor": FieldSpec(np.dtype(np.float64)),
    "deacc_factor": FieldSpec(np.dtype(np.float64)),
    "distance_wanted": FieldSpec(np.dtype(np.float64)),
    "time_wanted": FieldSpec(np.dtype(np.float64)),
    "lane_change": FieldSpec(np.dtype(bool)),
    "action_noise": FieldSpec(np.dtype(np.float64)),
}

STRING_DTYPE = np.dtype(object)  # stored as HDF5 variable-length UTF-8 strings

# Who produced an episode. Only "idm" episodes have driver parameters (and a driver noise seed);
# the others store NaN parameters and driver seed -1.
SOURCE_IDM = "idm"
SOURCE_HUMAN = "human"
SOURCES = (SOURCE_IDM, SOURCE_HUMAN)
HUMAN_LEVEL = "human"  # episodes/levels of a human episode
NO_DRIVER_SEED = -1
# Episode fields that version-1 shards lack, and how a reader fills them in (all episodes were IDM).
ADDED_IN_VERSION_2 = ("sources", "drivers")

# One row per episode, in ``episodes/``. ``starts`` are offsets into this shard's step arrays.
EPISODE_FIELDS: dict[str, FieldSpec] = {
    "starts": FieldSpec(np.dtype(np.int64)),
    "lengths": FieldSpec(np.dtype(np.int64)),
    "index": FieldSpec(np.dtype(np.int64)),  # episode number within the collection
    "seeds": FieldSpec(np.dtype(np.int64)),  # MetaDrive scenario seed
    "driver_seeds": FieldSpec(np.dtype(np.int64)),
    "roads": FieldSpec(STRING_DTYPE),
    "levels": FieldSpec(STRING_DTYPE),
    "sources": FieldSpec(STRING_DTYPE),  # one of SOURCES
    "drivers": FieldSpec(STRING_DTYPE),  # the IDM level, or the person's --driver name
    **DRIVER_PARAM_FIELDS,
    "success": FieldSpec(np.dtype(bool)),
    "arrival": FieldSpec(np.dtype(bool)),
    "collision": FieldSpec(np.dtype(bool)),
    "out_of_road": FieldSpec(np.dtype(bool)),
    "overspeed_steps": FieldSpec(np.dtype(np.int64)),
    "route_completion": FieldSpec(np.dtype(np.float64)),
    "returns": FieldSpec(np.dtype(np.float64)),
    "costs": FieldSpec(np.dtype(np.float64)),
}

# Compression, chosen by benchmarks/dataset_storage.py (docs/data.md has the numbers). BEV frames
# are mostly empty, so gzip level 1 compresses real frames ~26x (lzf: ~19x, and slower to read
# here); 4-step chunks keep the rows a random H=20 window decompresses beyond its own 21 to at
# most 7. Vector fields are read whole into RAM, so they use big chunks.
BEV_CHUNK_STEPS = 4
BEV_COMPRESSION = "gzip"
BEV_COMPRESSION_LEVEL = 1
VECTOR_CHUNK_STEPS = 4096
VECTOR_COMPRESSION = "lzf"
