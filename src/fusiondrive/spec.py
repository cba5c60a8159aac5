"""The facts every layer shares, on the ground floor (imports nothing above ``errors``).

- the observation modalities (which are vectors, which are images);
- ``COST_LIMIT``: the episodic cost limit kappa a dataset manifest falls back to;
- ``EVAL_SEED_START``: data scenario seeds stay below it, evaluation seeds start at it;
- the run-directory layout (file and folder names; ``algos/runs.py`` reads and writes it);
- ``DataSpec``: what an algorithm knows about its dataset to build its networks.

This module needs only numpy, so the evaluator and the report can read these facts without
importing torch or h5py.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fusiondrive.errors import UserError

VECTOR_MODALITIES = ("state", "lidar", "leader", "traffic", "route")
IMAGE_MODALITIES = ("bev",)  # uint8 images, read lazily from disk; vectors may be loaded into RAM
# The env's action, [B, 2] in [-1, 1], component by component; a negative throttle brakes.
ACTION_COMPONENTS = ("steering", "throttle")
# Where the "state" vector holds the ego speed: MetaDrive's StateObservation writes
# (v_kph + 1) / (max_speed_kph + 1) there, and the ego vehicle's max speed is MetaDrive's default
# 80 km/h (tests/envs checks both against the env's own speed_kph).
STATE_SPEED_INDEX = 3
STATE_SPEED_SCALE_KPH = 81.0


def speed_kph_from_state(value: Any) -> Any:
    """The ego speed in km/h from ``state[..., STATE_SPEED_INDEX]`` (an array or a tensor)."""
    return value * STATE_SPEED_SCALE_KPH - 1.0


# The "lidar" vector: LIDAR_BEAMS beams clockwise from the heading (1.5 degrees apart), each the
# distance to the nearest vehicle or object over LIDAR_RANGE_M (1: nothing within range).
LIDAR_BEAMS = 240
LIDAR_RANGE_M = 50.0
# The beams within +-15 degrees of the heading: what "the gap ahead" reads.
LIDAR_FRONT_BEAMS = np.r_[0:11, LIDAR_BEAMS - 10 : LIDAR_BEAMS]


def front_gap_m(lidar: np.ndarray) -> np.ndarray:
    """The gap ahead in metres (nearest return within 15 degrees of the heading) of ``lidar[..., 240]``."""
    return np.asarray(lidar)[..., LIDAR_FRONT_BEAMS].min(-1) * LIDAR_RANGE_M


# The "leader" vector: the vehicle ahead in the ego's own lane (or the lane it continues into), as a
# perception stack's tracked leader would give it and as the IDM drivers read it (MetaDrive's lane
# graph, not the lidar, which cannot tell a vehicle in the ego's lane from one beside it):
# [gap over LEADER_RANGE_M, 0.5 + closing speed / (2 * LEADER_CLOSING_SCALE_MPS), present].
# No leader within range reads [1, 0.5, 0]; both scaled values are clipped to [0, 1].
LEADER_DIM = 3
LEADER_RANGE_M = 50.0
LEADER_CLOSING_SCALE_MPS = 15.0
LEADER_GAP_INDEX, LEADER_CLOSING_INDEX, LEADER_PRESENT_INDEX = 0, 1, 2
# Seconds of simulated time per env step: MetaDrive's physics step (0.02 s) times its decision
# repeat (5), both left at MetaDrive's defaults (tests/envs checks the env's config against it).
STEP_SECONDS = 0.1


def leader_vector(gap_m: float | None, closing_mps: float) -> np.ndarray:
    """The "leader" observation of a gap (None: no leader in range) and a closing speed (ego minus leader)."""
    if gap_m is None or gap_m >= LEADER_RANGE_M:
        return np.array([1.0, 0.5, 0.0], dtype=np.float32)
    closing = 0.5 + closing_mps / (2.0 * LEADER_CLOSING_SCALE_MPS)
    return np.array([max(gap_m, 0.0) / LEADER_RANGE_M, min(max(closing, 0.0), 1.0), 1.0], dtype=np.float32)


def leader_gap_m(leader: np.ndarray) -> np.ndarray:
    """The gap to the leader in metres of ``leader[..., 3]`` (LEADER_RANGE_M when there is none)."""
    return np.asarray(leader)[..., LEADER_GAP_INDEX] * LEADER_RANGE_M


def leader_closing_mps(leader: np.ndarray) -> np.ndarray:
    """The closing speed (ego minus leader, m/s) of ``leader[..., 3]`` (0 when there is none)."""
    return (np.asarray(leader)[..., LEADER_CLOSING_INDEX] - 0.5) * 2.0 * LEADER_CLOSING_SCALE_MPS


def leader_present(leader: np.ndarray) -> np.ndarray:
    """Whether ``leader[..., 3]`` has a leader within LEADER_RANGE_M (bool)."""
    return np.asarray(leader)[..., LEADER_PRESENT_INDEX] == 1.0


# The "traffic" vector: the TRAFFIC_NEIGHBORS nearest other objects within TRAFFIC_RANGE_M of the
# ego, nearest first, each as [present, x, y, vx, vy] in the ego's frame at this step (x forward, y
# to the left; position in metres, ground velocity in m/s), positions scaled as
# 0.5 + value / (2 * TRAFFIC_RANGE_M) and velocities as 0.5 + value / (2 * TRAFFIC_SPEED_SCALE_MPS),
# clipped to [0, 1]; an empty slot reads [0, 0.5, 0.5, 0.5, 0.5]. What a tracker of the
# surrounding vehicles would give, in every lane and at junctions, where the "leader" vector
# (one lane) sees none of the crossing traffic.
TRAFFIC_NEIGHBORS = 6
TRAFFIC_FIELDS = 5
TRAFFIC_DIM = TRAFFIC_NEIGHBORS * TRAFFIC_FIELDS
TRAFFIC_RANGE_M = 40.0
TRAFFIC_SPEED_SCALE_MPS = 30.0


def traffic_vector(neighbors: np.ndarray) -> np.ndarray:
    """The "traffic" observation of ``neighbors [n, 4]`` (x, y, vx, vy in the ego's frame, m and
    m/s): the TRAFFIC_NEIGHBORS nearest within TRAFFIC_RANGE_M, scaled as the comment above says."""
    neighbors = np.asarray(neighbors, dtype=np.float64).reshape(-1, 4)
    distance = np.hypot(neighbors[:, 0], neighbors[:, 1])
    order = np.argsort(distance, kind="stable")
    kept = neighbors[order][distance[order] < TRAFFIC_RANGE_M][:TRAFFIC_NEIGHBORS]
    out = np.tile(np.array([0.0, 0.5, 0.5, 0.5, 0.5]), (TRAFFIC_NEIGHBORS, 1))
    out[: len(kept), 0] = 1.0
    out[: len(kept), 1:3] = 0.5 + kept[:, 0:2] / (2.0 * TRAFFIC_RANGE_M)
    out[: len(kept), 3:5] = 0.5 + kept[:, 2:4] / (2.0 * TRAFFIC_SPEED_SCALE_MPS)
    return np.clip(out, 0.0, 1.0).astype(np.float32).reshape(TRAFFIC_DIM)


def traffic_neighbors(traffic: np.ndarray) -> dict[str, np.ndarray]:
    """``traffic [..., TRAFFIC_DIM]`` back in metres and m/s: ``{"present" (bool), "x", "y",
    "vx", "vy"}``, each ``[..., TRAFFIC_NEIGHBORS]``."""
    traffic = np.asarray(traffic, dtype=np.float32)
    slots = traffic.reshape(*traffic.shape[:-1], TRAFFIC_NEIGHBORS, TRAFFIC_FIELDS)
    position = (slots[..., 1:3] - 0.5) * (2.0 * TRAFFIC_RANGE_M)
    velocity = (slots[..., 3:5] - 0.5) * (2.0 * TRAFFIC_SPEED_SCALE_MPS)
    return {
        "present": slots[..., 0] == 1.0,
        "x": position[..., 0],
        "y": position[..., 1],
        "vx": velocity[..., 0],
        "vy": velocity[..., 1],
    }


# The "route" vector: the bends of the lanes the ego will drive, along its route: the lane it is
# on and the ROUTE_LANES - 1 lanes that lane continues into on the route, each as
# [curvature, distance]: ROUTE_CURVATURE_SCALE_M / radius (0 for a straight lane, clipped to 1) and
# the distance from the ego to the lane's start along the lanes / ROUTE_RANGE_M (0 for the lane it
# is on). A lane that starts ROUTE_RANGE_M or more ahead, or that the route does not reach, reads
# [0, 1]: straight and out of range. What a map-based planner knows about the road ahead; the
# state vector's checkpoint entries give a bend radius too, but of the road's first lane, scaled by
# the road's width, which the ego's own lane differs from by up to the road's width.
ROUTE_LANES = 3
ROUTE_FIELDS = 2
ROUTE_DIM = ROUTE_LANES * ROUTE_FIELDS
ROUTE_RANGE_M = 50.0
ROUTE_CURVATURE_SCALE_M = 1.0  # radii down to 1 m are told apart; MetaDrive's tightest bend is 5 m


def route_vector(bends: list[tuple[float, float]]) -> np.ndarray:
    """The "route" observation of ``bends``, ``(radius m, distance m)`` per lane from the ego's own
    (``radius`` inf for a straight lane), as the comment above says; those past ROUTE_LANES or
    ROUTE_RANGE_M are left out."""
    out = np.tile(np.array([0.0, 1.0]), (ROUTE_LANES, 1))
    kept = [(r, d) for r, d in bends[:ROUTE_LANES] if d < ROUTE_RANGE_M]
    for slot, (radius, distance) in enumerate(kept):
        curvature = ROUTE_CURVATURE_SCALE_M / radius if radius > 0 else 1.0
        out[slot] = [curvature, max(distance, 0.0) / ROUTE_RANGE_M]
    return np.clip(out, 0.0, 1.0).astype(np.float32).reshape(ROUTE_DIM)


def route_bends(route: np.ndarray) -> dict[str, np.ndarray]:
    """``route [..., ROUTE_DIM]`` back in metres: ``{"radius", "distance"}``, each ``[...,
    ROUTE_LANES]``; a straight lane or an empty slot has radius inf."""
    route = np.asarray(route, dtype=np.float32)
    slots = route.reshape(*route.shape[:-1], ROUTE_LANES, ROUTE_FIELDS)
    curvature = slots[..., 0]
    with np.errstate(divide="ignore"):
        radius = np.where(curvature > 0, ROUTE_CURVATURE_SCALE_M / curvature, np.inf)
    return {"radius": radius.astype(np.float32), "distance": slots[..., 1] * ROUTE_RANGE_M}


# The paper's episodic cost limit kappa; a dataset manifest may record another as "cost_limit".
COST_LIMIT = 1.0

# Collected scenario seeds of collection seeds 0-9 are seed * 100_000 + i, all below this;
# evaluation draws from here up.
EVAL_SEED_START = 1_000_000
# Collection seeds 10 and up put their scenario seeds from here up (data/collect.py,
# ``scenario_seed``): evaluation ranges (test, validation, calibration) stay below it.
HIGH_DATA_SEED_START = 10_000_000
# Validation scenario seeds (model selection, budget calibration, checkpoint curves) start here:
# their own range, above the test seeds [EVAL_SEED_START, VALIDATION_SEED_START), never mixed.
VALIDATION_SEED_START = 2_000_000
# What `fusiondrive calibrate` writes into a run directory (budgets chosen on validation seeds).
CALIBRATION_FILE = "calibration.json"
CALIBRATION_DIR = "calibration"  # its sweep: one evaluation per candidate budget

# A run directory (docs/training.md):
#   RUN/run.json               algo, config, seed, data spec, dataset fingerprint, env_config, seeds
#   RUN/checkpoints/last.pt    latest checkpoint (resume point), written atomically
#   RUN/checkpoints/final.pt   the weights at the last step (what evaluation loads)
#   RUN/metrics.jsonl          one JSON object per logged step
#   RUN/tb/                    TensorBoard events
RUN_FILE = "run.json"
CHECKPOINT_DIR = "checkpoints"
LAST_CHECKPOINT = "last.pt"
FINAL_CHECKPOINT = "final.pt"
METRICS_FILE = "metrics.jsonl"
TB_DIR = "tb"


def manifest_cost_limit(manifest: dict[str, Any] | None) -> float:
    """The kappa a dataset manifest records, ``COST_LIMIT`` when it records none."""
    return float((manifest or {}).get("cost_limit", COST_LIMIT))


@dataclass
class DataSpec:
    """What an algorithm needs to know about its dataset to build its networks."""

    modalities: tuple[str, ...]
    obs_shapes: dict[str, tuple[int, ...]]
    # Per vector modality (mean, std) from the training data: observation normalization.
    obs_mean: dict[str, np.ndarray] = field(default_factory=dict)
    obs_std: dict[str, np.ndarray] = field(default_factory=dict)
    action_dim: int = len(ACTION_COMPONENTS)
    horizon: int = 1000  # the env's episode step limit
    max_episode_return: float = 1.0
    max_episode_cost: float = 1.0
    cost_limit: float = COST_LIMIT  # kappa, episodic
    # The cost's speed limit (the env config's cost.speed_limit_kph); None: unknown.
    speed_limit_kph: float | None = None
    # Per road, every episode's [cost, return]: conditioned policies pick feasible targets from it.
    episode_outcomes: dict[str, list[list[float]]] = field(default_factory=dict)

    @classmethod
    def from_dataset(
        cls, dataset: Any, modalities: tuple[str, ...], cost_limit: float = COST_LIMIT
    ) -> DataSpec:
        missing = [m for m in modalities if m not in dataset.modalities]
        if missing:
            raise UserError(
                f"the config needs modalities {missing} but the dataset has only {list(dataset.modalities)}; "
                "collect with them (e.g. drop --no-bev) or switch them off in the config"
            )
        stats = dataset.obs_stats()
        vec = [m for m in modalities if m in VECTOR_MODALITIES]
        return cls(
            modalities=tuple(modalities),
            obs_shapes={m: tuple(dataset.obs_shapes[m]) for m in modalities},
            obs_mean={m: np.asarray(stats[m][0], dtype=np.float32) for m in vec},
            obs_std={m: np.asarray(stats[m][1], dtype=np.float32) for m in vec},
            horizon=int(dataset.env_config.horizon),
            max_episode_return=float(np.max(dataset.episode_returns)),
            max_episode_cost=float(np.max(dataset.episode_costs)),
            cost_limit=cost_limit,
            speed_limit_kph=float(dataset.env_config.cost.speed_limit_kph),
            episode_outcomes=_episode_outcomes(dataset),
        )

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["obs_mean"] = {k: v.tolist() for k, v in self.obs_mean.items()}
        out["obs_std"] = {k: v.tolist() for k, v in self.obs_std.items()}
        out["obs_shapes"] = {k: list(v) for k, v in self.obs_shapes.items()}
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DataSpec:
        data = dict(data)
        data["modalities"] = tuple(data["modalities"])
        data["obs_shapes"] = {k: tuple(v) for k, v in data["obs_shapes"].items()}
        data["obs_mean"] = {k: np.asarray(v, dtype=np.float32) for k, v in data["obs_mean"].items()}
        data["obs_std"] = {k: np.asarray(v, dtype=np.float32) for k, v in data["obs_std"].items()}
        return cls(**data)


def _episode_outcomes(dataset: Any) -> dict[str, list[list[float]]]:
    table: dict[str, list[list[float]]] = {}
    roads = [r.decode() if isinstance(r, bytes) else str(r) for r in dataset.episode_roads]
    for road, cost, ret in zip(roads, dataset.episode_costs, dataset.episode_returns, strict=True):
        table.setdefault(road, []).append([round(float(cost), 4), round(float(ret), 4)])
    return table
