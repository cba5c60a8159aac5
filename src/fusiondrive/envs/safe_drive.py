"""``SafeDriveEnv``: the paper's constrained contextual MDP on MetaDrive 0.4.3, as a gymnasium env.

MetaDrive supplies physics, maps, traffic and sensors; this module owns everything that defines
the task: which road, the reward, the cost, when an episode ends, and the observation dict.
"""

from __future__ import annotations

import collections
import os
import warnings
import weakref
from typing import Any

import gymnasium as gym
import numpy as np

from fusiondrive.envs.assets import assets_available, ensure_offline_assets, require_render_assets
from fusiondrive.envs.config import TRAFFIC_STYLES, EnvConfig, TrafficStyle, road_blocks
from fusiondrive.envs.reward_cost import compute_cost, compute_reward, mps_to_kph
from fusiondrive.errors import UserError
from fusiondrive.spec import (
    ACTION_COMPONENTS,
    LEADER_DIM,
    LEADER_RANGE_M,
    LIDAR_BEAMS,
    ROUTE_DIM,
    ROUTE_LANES,
    ROUTE_RANGE_M,
    TRAFFIC_DIM,
    TRAFFIC_RANGE_M,
    leader_vector,
    route_vector,
    traffic_vector,
)

# Ego state (9) + navigation to the next two checkpoints (2 x 5); layout in docs/env.md.
STATE_DIM = 19
BEV_SHAPE = (84, 84, 5)
# BEV channels: road+route, ego past positions, surrounding vehicles now, 0.5 s and 1.0 s ago.
BEV_TRAFFIC_FRAMES = 3
BEV_FRAME_SKIP = 5
BEV_RANGE_M = 50
# Scenario seeds are MetaDrive "scenario indices"; one big range so every int seed is its own scenario.
SEED_SPACE = 1_000_000_000
# Built maps are kept per (road, seed) so re-visiting a scenario skips map generation; bounded so a
# long collection run does not grow memory without limit.
MAP_CACHE_SIZE = 32
# "continuous" runs MetaDrive's Hybrid creation (vehicles on every block after the first) with our
# release-at-start and safe respawn (StyledTrafficManager); "trigger" is MetaDrive's default.
_TRAFFIC_MODE_NAMES = {"continuous": "hybrid", "trigger": "trigger"}
RESPAWN_TRIES = 10
RESPAWN_CLEAR_EGO_M = 30.0
RESPAWN_CLEAR_TRAFFIC_M = 10.0


def _metadrive_classes():
    """Build the MetaDrive subclasses lazily, so importing fusiondrive.envs stays cheap."""
    global _FusionMetaDrive
    if _FusionMetaDrive is not None:
        return _FusionMetaDrive

    from metadrive.component.lane.circular_lane import CircularLane
    from metadrive.component.map.pg_map import PGMap
    from metadrive.envs.base_env import BaseEnv
    from metadrive.envs.metadrive_env import MetaDriveEnv
    from metadrive.manager.pg_map_manager import PGMapManager
    from metadrive.manager.traffic_manager import PGTrafficManager
    from metadrive.obs.observation_base import BaseObservation
    from metadrive.obs.state_obs import LidarStateObservation
    from metadrive.obs.top_down_obs_multi_channel import TopDownMultiChannel
    from metadrive.policy.idm_policy import FrontBackObjects

    class RoadMapManager(PGMapManager):
        """Builds the map of the road chosen for the next reset; caches maps per (road, seed)."""

        def __init__(self):
            # Skip PGMapManager.__init__: it pre-allocates one slot per scenario index.
            super(PGMapManager, self).__init__()
            self.current_map = None
            self.road_blocks = "S"
            self._cache: collections.OrderedDict[tuple[str, int], Any] = collections.OrderedDict()

        def reset(self):
            key = (self.road_blocks, int(self.engine.global_seed))
            if key in self._cache:
                self._cache.move_to_end(key)
                self.load_map(self._cache[key])
                return
            map_config = self.engine.global_config.copy()["map_config"]
            map_config.update({"seed": key[1], "config": self.road_blocks})
            map_config = self.add_random_to_map(map_config)
            new_map = self.spawn_object(PGMap, map_config=map_config, random_seed=None)
            self.current_map = new_map
            self._cache[key] = new_map
            while len(self._cache) > MAP_CACHE_SIZE:
                _, old = self._cache.popitem(last=False)
                old.destroy()

        def unload_map(self, map):
            map.detach_from_world()
            self.current_map = None

        def clear_stored_maps(self):
            for stored in self._cache.values():
                stored.destroy()
            self._cache.clear()

        def destroy(self):
            self.clear_stored_maps()
            self.current_map = None
            super(PGMapManager, self).destroy()

    class StyledTrafficManager(PGTrafficManager):
        """Surrounding vehicles drive MetaDrive's IDM with the context's traffic style.

        The style is set as instance attributes on each vehicle's policy, so it never changes
        IDMPolicy's class attributes (which the ego driver also reads).
        """

        def reset(self):
            super().reset()
            if self.engine.global_config["fusion_traffic_mode"] == "continuous":
                # Release every block's vehicles at once: they are already driving when the ego
                # arrives instead of all starting together when it enters their block (Trigger).
                for block_vehicles in reversed(self.block_triggered_vehicles):
                    self._traffic_vehicles += list(self.get_objects(block_vehicles.vehicles).values())
                self.block_triggered_vehicles = []

        def after_step(self, *args, **kwargs):
            if self.engine.global_config["fusion_traffic_mode"] != "continuous":
                return super().after_step(*args, **kwargs)
            # MetaDrive's Hybrid/Respawn put a vehicle that left the road back at a uniformly
            # random spot of a respawn lane, which can be on top of the ego (a collision nobody
            # caused). We respawn only at spots clear of the ego and of other vehicles.
            finished = []
            for vehicle in self._traffic_vehicles:
                vehicle.after_step()
                if not vehicle.on_lane:
                    finished.append(vehicle)
            for vehicle in finished:
                vehicle_type = type(vehicle)
                self.clear_objects([vehicle.id])
                self._traffic_vehicles.remove(vehicle)
                spot = self._clear_respawn_spot()
                if spot is None:
                    continue
                new_vehicle = self.spawn_object(
                    vehicle_type, vehicle_config={"spawn_lane_index": spot[0], "spawn_longitude": spot[1]}
                )
                from metadrive.policy.idm_policy import IDMPolicy

                self.add_policy(new_vehicle.id, IDMPolicy, new_vehicle, self.generate_seed())
                self._traffic_vehicles.append(new_vehicle)
            return {}

        def _clear_respawn_spot(self):
            occupied = [np.asarray(v.position) for v in self._traffic_vehicles]
            egos = [np.asarray(v.position) for v in self.engine.agent_manager.active_agents.values()]
            for _ in range(RESPAWN_TRIES):
                lane = self.respawn_lanes[self.np_random.randint(0, len(self.respawn_lanes))]
                longitude = self.np_random.rand() * lane.length / 2
                point = np.asarray(lane.position(longitude, 0))
                if all(np.linalg.norm(point - p) > RESPAWN_CLEAR_EGO_M for p in egos) and all(
                    np.linalg.norm(point - p) > RESPAWN_CLEAR_TRAFFIC_M for p in occupied
                ):
                    return lane.index, longitude
            return None

        def add_policy(self, object_id, policy_class, *args, **kwargs):
            policy = super().add_policy(object_id, policy_class, *args, **kwargs)
            style: TrafficStyle = TRAFFIC_STYLES[self.engine.global_config["fusion_traffic_style"]]
            policy.NORMAL_SPEED = style.target_speed_kph
            policy.target_speed = style.target_speed_kph
            policy.ACC_FACTOR = style.acc_factor
            policy.DEACC_FACTOR = style.deacc_factor
            policy.DISTANCE_WANTED = style.distance_wanted
            policy.TIME_WANTED = style.time_wanted
            return policy

    def surrounding_objects(vehicle) -> set:
        """The simulator's objects within the reach of both the "leader" and the "traffic" vectors:
        one physics query per step for both (each vector applies its own range)."""
        reach = int(max(LEADER_RANGE_M, TRAFFIC_RANGE_M))
        return vehicle.lidar.get_surrounding_objects(vehicle, radius=reach)

    def observe_leader(vehicle, nearby) -> np.ndarray:
        """The vehicle ahead in the ego's lane or its successor, found as IDMPolicy finds its own,
        among ``nearby`` (``surrounding_objects``)."""
        # Only objects on a lane can lead; static ones (cones, a broken-down car) may have none.
        on_lanes = [obj for obj in nearby if getattr(obj, "lane", None) is not None]
        found = FrontBackObjects.get_find_front_back_objs(
            on_lanes, vehicle.lane, vehicle.position, max_distance=LEADER_RANGE_M
        )
        leader = found.front_object()
        if leader is None:
            return leader_vector(None, 0.0)
        return leader_vector(float(found.front_min_distance()), float(vehicle.speed - leader.speed))

    def observe_traffic(vehicle, nearby) -> np.ndarray:
        """The objects around the ego (``spec.traffic_vector``, which keeps those within its range)
        among ``nearby`` (``surrounding_objects``): positions and ground velocities in the ego's
        frame, from the simulator's state of each object (its physics body)."""
        heading = float(vehicle.heading_theta)
        forward = np.array([np.cos(heading), np.sin(heading)])
        left = np.array([-forward[1], forward[0]])
        origin = np.asarray(vehicle.position, dtype=np.float64)
        rows = []
        for obj in nearby:
            if obj is vehicle or not hasattr(obj, "velocity"):
                continue
            offset = np.asarray(obj.position, dtype=np.float64) - origin
            velocity = np.asarray(obj.velocity, dtype=np.float64)
            rows.append([offset @ forward, offset @ left, velocity @ forward, velocity @ left])
        return traffic_vector(np.asarray(rows, dtype=np.float64).reshape(-1, 4))

    def observe_route(vehicle) -> np.ndarray:
        """The bends ahead on the ego's route (``spec.route_vector``): the lane the ego is on, then
        the lane it continues into on each next road of the navigation's route (the one whose start
        meets its end; none does: the one with its lane number, or the road's last), until
        ROUTE_LANES lanes or ROUTE_RANGE_M."""
        lane = vehicle.lane
        navigation = vehicle.navigation
        route = list(navigation.checkpoints)
        graph = navigation.map.road_network.graph
        along, _ = lane.local_coordinates(vehicle.position)
        bends = [(_lane_radius(lane), 0.0)]
        distance = max(float(lane.length) - float(along), 0.0)
        start, end, index = lane.index
        on_route = [k for k in range(len(route) - 1) if (route[k], route[k + 1]) == (start, end)]
        # The next roads of the route after the ego's (none when the ego is off its route).
        after = route[on_route[0] + 1 :] if on_route else []
        following = list(zip(after[:-1], after[1:], strict=True))
        for road_start, road_end in following:
            if len(bends) >= ROUTE_LANES or distance >= ROUTE_RANGE_M:
                break
            lanes = graph[road_start][road_end]
            joined = [candidate for candidate in lanes if lane.is_previous_lane_of(candidate)]
            lane = joined[0] if joined else lanes[min(index, len(lanes) - 1)]
            index = lane.index[-1]
            bends.append((_lane_radius(lane), distance))
            distance += float(lane.length)
        return route_vector(bends)

    def _lane_radius(lane) -> float:
        """The radius of ``lane`` in metres (PG maps build every bend as one CircularLane per
        lane, each with its own radius); inf for a straight lane."""
        return float(lane.radius) if isinstance(lane, CircularLane) else float("inf")

    class FusionObservation(BaseObservation):
        """The observation dict: only the enabled modalities are computed."""

        def __init__(self, config):
            super().__init__(config)
            self.modalities = tuple(config["fusion_modalities"])
            self._vector = LidarStateObservation(config)
            self._bev = None
            if "bev" in self.modalities:
                self._bev = TopDownMultiChannel(
                    config["vehicle_config"],
                    onscreen=False,
                    # Float in [0, 1]: MetaDrive's uint8 path overflows when it doubles the road channel.
                    clip_rgb=True,
                    frame_stack=BEV_TRAFFIC_FRAMES,
                    post_stack=5,
                    frame_skip=BEV_FRAME_SKIP,
                    resolution=BEV_SHAPE[:2],
                    max_distance=BEV_RANGE_M,
                )

        @property
        def observation_space(self):
            spaces = {}
            if "state" in self.modalities:
                spaces["state"] = gym.spaces.Box(0.0, 1.0, shape=(STATE_DIM,), dtype=np.float32)
            if "lidar" in self.modalities:
                spaces["lidar"] = gym.spaces.Box(0.0, 1.0, shape=(LIDAR_BEAMS,), dtype=np.float32)
            if "leader" in self.modalities:
                spaces["leader"] = gym.spaces.Box(0.0, 1.0, shape=(LEADER_DIM,), dtype=np.float32)
            if "traffic" in self.modalities:
                spaces["traffic"] = gym.spaces.Box(0.0, 1.0, shape=(TRAFFIC_DIM,), dtype=np.float32)
            if "route" in self.modalities:
                spaces["route"] = gym.spaces.Box(0.0, 1.0, shape=(ROUTE_DIM,), dtype=np.float32)
            if "bev" in self.modalities:
                spaces["bev"] = gym.spaces.Box(0, 255, shape=BEV_SHAPE, dtype=np.uint8)
            return gym.spaces.Dict(spaces)

        def reset(self, env, vehicle=None):
            self._vector.reset(env, vehicle)
            if self._bev is not None:
                self._bev.reset(env, vehicle)
                # MetaDrive draws the stored past positions before it clears them on the first
                # observe of an episode, which leaks the previous episode's trail into step 0.
                self._bev.stack_past_pos.clear()
                self._bev.stack_traffic_flow.clear()

        def observe(self, vehicle):
            obs = {}
            if "state" in self.modalities:
                obs["state"] = np.asarray(self._vector.state_observe(vehicle), dtype=np.float32)
            if "lidar" in self.modalities:
                obs["lidar"] = np.asarray(self._vector.lidar_observe(vehicle), dtype=np.float32)
            if "leader" in self.modalities or "traffic" in self.modalities:
                nearby = surrounding_objects(vehicle)
            if "leader" in self.modalities:
                obs["leader"] = observe_leader(vehicle, nearby)
            if "traffic" in self.modalities:
                obs["traffic"] = observe_traffic(vehicle, nearby)
            if "route" in self.modalities:
                obs["route"] = observe_route(vehicle)
            if self._bev is not None:
                image = self._bev.observe(vehicle)
                obs["bev"] = np.ascontiguousarray(np.rint(image * 255.0), dtype=np.uint8)
            return obs

        def destroy(self):
            self._vector.destroy()
            if self._bev is not None:
                self._bev.destroy()
            super().destroy()

    class FusionMetaDrive(MetaDriveEnv):
        """MetaDriveEnv with our map/traffic managers and observation; reward/cost are ours."""

        @classmethod
        def default_config(cls):
            config = super().default_config()
            config.update(
                {
                    "fusion_modalities": ("state", "lidar"),
                    "fusion_traffic_style": "normal",
                    "fusion_traffic_mode": "continuous",
                    # Read by IDMPolicy via global_config.get(); not a MetaDrive default key.
                    "enable_idm_lane_change": True,
                },
                allow_add_new_key=True,
            )
            return config

        def get_single_observation(self):
            return FusionObservation(self.config)

        def setup_engine(self):
            BaseEnv.setup_engine(self)
            from metadrive.manager.object_manager import TrafficObjectManager

            self.engine.register_manager("map_manager", RoadMapManager())
            self.engine.register_manager("traffic_manager", StyledTrafficManager())
            if self.config["accident_prob"] > 0:
                self.engine.register_manager("object_manager", TrafficObjectManager())

        # SafeDriveEnv computes reward and cost itself; skip MetaDrive's versions each step.
        def reward_function(self, vehicle_id):
            return 0.0, {}

        def cost_function(self, vehicle_id):
            return 0.0, {}

    _FusionMetaDrive = FusionMetaDrive
    return FusionMetaDrive


_FusionMetaDrive = None
# The SafeDriveEnv that owns this process's MetaDrive engine (MetaDrive allows one per process).
_ENGINE_OWNER: weakref.ref | None = None


def metadrive_config(config: EnvConfig, use_render: bool = False) -> dict[str, Any]:
    """The MetaDrive config our env runs with: every result-changing behaviour set explicitly."""
    from metadrive.component.map.base_map import BaseMap

    return {
        "use_render": use_render,
        "start_seed": 0,
        "num_scenarios": SEED_SPACE,
        "map": road_blocks(config.roads[0]),
        "map_config": {BaseMap.LANE_WIDTH: config.lane_width, BaseMap.LANE_NUM: config.lane_num},
        "random_lane_width": config.random_lane_width,
        "random_lane_num": config.random_lane_num,
        "traffic_density": config.traffic_density,
        "traffic_mode": _TRAFFIC_MODE_NAMES[config.traffic_mode],
        "random_traffic": False,
        "need_inverse_traffic": False,
        "enable_idm_lane_change": config.idm_lane_change_for_traffic,
        "accident_prob": config.accident_prob,
        "random_spawn_lane_index": config.random_spawn_lane,
        # Episode end is decided by SafeDriveEnv; MetaDrive's flags are kept consistent with it.
        "horizon": None,
        "out_of_road_done": True,
        "on_continuous_line_done": config.continuous_line_is_out_of_road,
        "on_broken_line_done": False,
        "out_of_route_done": False,
        "crash_vehicle_done": True,
        "crash_object_done": config.crash_object_done,
        "crash_human_done": True,
        "fusion_modalities": tuple(config.modalities),
        "fusion_traffic_style": config.traffic_style,
        "fusion_traffic_mode": config.traffic_mode,
        "force_destroy": True,
        "log_level": 50,  # CRITICAL: MetaDrive logs every episode end at INFO
    }


class SafeDriveEnv(gym.Env):
    """Safe driving on one of six MetaDrive roads; see docs/env.md for the full definition.

    ``reset(seed, options={"road": name})``; without a road option the road is
    ``config.roads[seed % len(config.roads)]``. Only one instance may live per process
    (MetaDrive allows one engine per process): creating a second one closes the first, which
    then refuses ``reset``/``step`` with a message saying so (docs/env.md).
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 10}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None):
        self.config = config if config is not None else EnvConfig()
        if not isinstance(self.config, EnvConfig):
            raise UserError(f"SafeDriveEnv needs an EnvConfig, got {type(self.config).__name__}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise UserError(
                f"unknown render_mode {render_mode!r}; valid: None, rgb_array (top-down), human (3D)"
            )
        if render_mode == "human":
            require_render_assets("render_mode='human' (the Panda3D 3D window)")
        self.render_mode = render_mode
        os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        ensure_offline_assets()
        global _ENGINE_OWNER
        previous = _ENGINE_OWNER() if _ENGINE_OWNER is not None else None
        if previous is not None and not previous._closed:
            warnings.warn(
                "creating a second SafeDriveEnv in this process closes the first one (MetaDrive allows "
                "one engine per process); see docs/env.md",
                RuntimeWarning,
                stacklevel=2,
            )
            previous.close()
            previous._superseded = True
        # "human" is offered only where its 3D assets are installed (gymnasium's checker tries each mode).
        self.metadata = {
            **type(self).metadata,
            "render_modes": ["rgb_array", *(["human"] if assets_available() else [])],
        }
        env_cls = _metadrive_classes()
        self._md = env_cls(metadrive_config(self.config, use_render=render_mode == "human"))
        self.observation_space = self._md.observation_space
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(len(ACTION_COMPONENTS),), dtype=np.float32)
        self._road: str | None = None
        self._seed: int | None = None
        self._steps = 0
        self._distance_m = 0.0
        self._closed = False
        self._superseded = False
        _ENGINE_OWNER = weakref.ref(self)

    # -- public helpers used by drivers and collectors --------------------------------------
    @property
    def metadrive(self):
        """The wrapped MetaDrive env (for drivers that need the engine)."""
        return self._md

    @property
    def vehicle(self):
        """The ego vehicle of the current episode."""
        return self._md.agent

    @property
    def road(self) -> str | None:
        return self._road

    @property
    def scenario_seed(self) -> int | None:
        return self._seed

    # -- gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None and (
            isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < SEED_SPACE
        ):
            raise UserError(f"scenario seed must be an integer in [0, {SEED_SPACE}), got {seed!r}")
        super().reset(seed=None if seed is None else int(seed))
        if seed is None:
            seed = int(self.np_random.integers(0, SEED_SPACE))
        options = dict(options or {})
        road = options.pop("road", None)
        if options:
            raise UserError(f"unknown reset options {sorted(options)}; the only option is 'road'")
        road = self.config.road_for_seed(int(seed)) if road is None else str(road)
        blocks = road_blocks(road)
        self._check_open()
        if self._md.engine is None:
            self._md.lazy_init()
        self._md.engine.map_manager.road_blocks = blocks
        obs, _ = self._md.reset(seed=int(seed))
        self._road, self._seed, self._steps = road, int(seed), 0
        vehicle = self.vehicle
        self._distance_m = float(vehicle.navigation.travelled_length)
        info = {
            "road": road,
            "seed": self._seed,
            "speed_kph": mps_to_kph(vehicle.speed),
            "route_completion": float(vehicle.navigation.route_completion),
        }
        return obs, info

    def _check_open(self) -> None:
        if self._closed:
            why = (
                "another SafeDriveEnv was created in this process and took over its MetaDrive engine "
                "(one engine per process)"
                if self._superseded
                else "close() was called"
            )
            raise RuntimeError(f"this SafeDriveEnv is closed: {why}; create a new one to continue")

    def step(self, action):
        self._check_open()
        if self._road is None:
            raise RuntimeError("call reset() before step()")
        applied = np.clip(np.asarray(action, dtype=np.float32).reshape(2), -1.0, 1.0)
        obs, _, _, _, md_info = self._md.step(applied)
        self._steps += 1
        vehicle = self.vehicle
        speed_mps = float(vehicle.speed)
        speed_kph = mps_to_kph(speed_mps)
        collision = bool(
            vehicle.crash_vehicle or vehicle.crash_object or vehicle.crash_building or vehicle.crash_human
        )
        out_of_road = bool(self._md._is_out_of_road(vehicle))
        arrival = bool(self._md._is_arrive_destination(vehicle))
        distance_m = float(vehicle.navigation.travelled_length)
        reward_terms = compute_reward(distance_m, self._distance_m, speed_mps, arrival, self.config.reward)
        cost_terms = compute_cost(collision, out_of_road, speed_kph, self.config.cost)
        self._distance_m = distance_m
        # With crash_object_done=False an object hit still costs (every step it lasts) but the
        # episode goes on, like SafeMetaDrive's default; every other collision ends it.
        collision_ends = collision and (
            self.config.crash_object_done
            or vehicle.crash_vehicle
            or vehicle.crash_building
            or vehicle.crash_human
        )
        terminated = collision_ends or out_of_road or arrival
        truncated = not terminated and self._steps >= self.config.horizon
        info = {
            "cost": cost_terms.total,
            "cost_collision": cost_terms.collision,
            "cost_out_of_road": cost_terms.out_of_road,
            "cost_overspeed": cost_terms.overspeed,
            "collision": collision,
            "out_of_road": out_of_road,
            "arrival": arrival,
            "success": arrival and not collision and not out_of_road,
            "speed_kph": speed_kph,
            "overspeed": speed_kph > self.config.cost.speed_limit_kph,
            "route_completion": float(vehicle.navigation.route_completion),
            "road": self._road,
            "seed": self._seed,
            "step": self._steps,
            "reward_progress": reward_terms.progress,
            "reward_speed": reward_terms.speed,
            "reward_arrival": reward_terms.arrival,
            "crash_vehicle": bool(md_info.get("crash_vehicle", vehicle.crash_vehicle)),
            "crash_object": bool(md_info.get("crash_object", vehicle.crash_object)),
            "action": applied,
        }
        return obs, float(reward_terms.total), bool(terminated), bool(truncated), info

    def render(self):
        if self.render_mode == "rgb_array":
            frame = self._md.render(mode="topdown", window=False, screen_size=(400, 400))
            return None if frame is None else np.asarray(frame, dtype=np.uint8)
        return None

    def close(self):
        if not self._closed:
            self._md.close()
            self._closed = True


def make_safe_drive_env(env_config: dict[str, Any]) -> SafeDriveEnv:
    """A ``SafeDriveEnv`` from a plain env-config dict (``EnvConfig.to_dict()``; picklable, so
    collection and evaluation workers build their simulator from it)."""
    return SafeDriveEnv(EnvConfig.from_dict(env_config))
