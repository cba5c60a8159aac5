"""One evaluation episode in one worker, and running many of them through the executor.

A worker owns one environment and one policy, both built once by ``init_worker`` (MetaDrive
allows one engine per process, and loading a checkpoint per episode would waste time). Each
task is one whole episode: it runs until the environment ends it, so every requested episode
is counted however long it takes.
"""

from __future__ import annotations

import functools
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fusiondrive.eval.metrics import EpisodeRecord
from fusiondrive.executor import ExecutorConfig, run_tasks
from fusiondrive.policy import Policy

# Frames recorded for the case-study GIF: every ``FRAME_STRIDE``-th step, at most ``MAX_FRAMES``.
FRAME_STRIDE = 2
MAX_FRAMES = 400
# An env that has not ended an episode this many steps past its horizon is broken, not slow.
HORIZON_SLACK = 10


@dataclass(frozen=True)
class EpisodeTask:
    seed: int
    road: str
    horizon: int
    target_return: float | None = None
    cost_budget: float | None = None
    record_frames: bool = False
    # Observation keys the policy sees; None = all. Recording frames may add a BEV the policy
    # was not trained on, and the policy must not see it.
    policy_modalities: tuple[str, ...] | None = None


@dataclass
class EpisodeOutcome:
    """What a worker sends back: the record plus timings and (optionally) case-study frames."""

    record: EpisodeRecord
    env_seconds: float
    policy_seconds: float
    frames: dict[str, np.ndarray] | None = None


@dataclass
class WorkerState:
    env: Any
    policy: Policy


@dataclass
class RolloutResult:
    records: list[EpisodeRecord]  # in task order
    retries: list[dict[str, Any]]
    env_seconds: float
    policy_seconds: float
    wall_seconds: float
    frames: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # road -> frames

    @property
    def steps(self) -> int:
        return sum(r.length for r in self.records)


def init_worker(env_factory: Callable[[], Any], policy_factory: Callable[[], Policy]) -> WorkerState:
    """Executor ``init_fn`` (bind the factories with ``functools.partial``)."""
    state = WorkerState(env=env_factory(), policy=policy_factory())
    if "torch" in sys.modules:
        # One worker process per core: torch's intra-op threads would only contend with the
        # other workers (measured: 7 ms/step with 1 thread vs 67 ms with 2 on a busy 2-core box).
        sys.modules["torch"].set_num_threads(1)
    return state


def _batch(obs: dict[str, np.ndarray], keys: tuple[str, ...] | None) -> dict[str, np.ndarray]:
    return {key: np.asarray(value)[None] for key, value in obs.items() if keys is None or key in keys}


def run_episode(state: WorkerState, task: EpisodeTask) -> EpisodeOutcome:
    """Executor ``task_fn``: drive one episode to its end with batch size 1."""
    env, policy = state.env, state.policy
    obs, _ = env.reset(seed=task.seed, options={"road": task.road})
    # The expert reads the env after its reset, so the policy is reset second.
    policy.reset(1, target_return=task.target_return, cost_budget=task.cost_budget, envs=[env])
    totals = dict.fromkeys(("reward", "cost", "cost_collision", "cost_out_of_road", "cost_overspeed"), 0.0)
    length = overspeed_steps = 0
    collision = out_of_road = False
    info: dict[str, Any] = {}
    env_seconds = policy_seconds = 0.0
    frames: dict[str, list] = {"bev": [], "reward": [], "cost": [], "speed_kph": [], "step": []}
    terminated = truncated = False
    while not (terminated or truncated):
        if task.record_frames and length % FRAME_STRIDE == 0 and len(frames["step"]) < MAX_FRAMES:
            frames["bev"].append(np.asarray(obs["bev"]))
            frames["step"].append(length)
            frames["reward"].append(totals["reward"])
            frames["cost"].append(totals["cost"])
            frames["speed_kph"].append(float(info.get("speed_kph", 0.0)))
        start = time.perf_counter()
        action = policy.act(_batch(obs, task.policy_modalities))
        middle = time.perf_counter()
        obs, reward, terminated, truncated, info = env.step(np.asarray(action, dtype=np.float32)[0])
        env_seconds += time.perf_counter() - middle
        policy_seconds += middle - start
        cost = float(info["cost"])
        policy.observe(np.array([reward], dtype=np.float32), np.array([cost], dtype=np.float32))
        totals["reward"] += float(reward)
        totals["cost"] += cost
        for term in ("cost_collision", "cost_out_of_road", "cost_overspeed"):
            totals[term] += float(info[term])
        length += 1
        overspeed_steps += int(bool(info["overspeed"]))
        collision = collision or bool(info["collision"])
        out_of_road = out_of_road or bool(info["out_of_road"])
        if length > task.horizon + HORIZON_SLACK:
            raise RuntimeError(
                f"episode seed={task.seed} road={task.road} ran {length} steps, "
                f"past its horizon {task.horizon}"
            )
    record = EpisodeRecord(
        seed=task.seed,
        road=task.road,
        length=length,
        success=bool(info["success"]),
        arrival=bool(info["arrival"]),
        collision=collision,
        out_of_road=out_of_road,
        overspeed_steps=overspeed_steps,
        timeout=bool(truncated and not terminated),
        **totals,
    )
    packed = None
    if task.record_frames and frames["step"]:
        packed = {
            "bev": np.stack(frames["bev"]).astype(np.uint8),
            **{k: np.asarray(frames[k], dtype=np.float32) for k in ("reward", "cost", "speed_kph")},
            "step": np.asarray(frames["step"], dtype=np.int64),
        }
    return EpisodeOutcome(record, env_seconds, policy_seconds, packed)


def run_episodes_in_process(
    env_factory: Callable[[], Any],
    policy_factory: Callable[[], Policy],
    tasks: Sequence[EpisodeTask],
    progress: Callable[[int, int], None] | None = None,
) -> RolloutResult:
    """Every task in this process, in order, on one simulator that is closed at the end.

    The same records as ``run_episodes`` (a task's result depends only on the task), without
    starting a worker; for callers that run many small evaluations in one long-lived process.
    MetaDrive allows one engine per process, so this process must hold no other simulator.
    """
    start = time.perf_counter()
    state = init_worker(env_factory, policy_factory)
    outcomes: list[EpisodeOutcome] = []
    try:
        for done, task in enumerate(tasks, start=1):
            outcomes.append(run_episode(state, task))
            if progress is not None:
                progress(done, len(tasks))
    finally:
        close = getattr(state.env, "close", None)
        if close is not None:
            close()
    frames: dict[str, dict[str, np.ndarray]] = {}
    for outcome in outcomes:
        if outcome.frames is not None and outcome.record.road not in frames:
            frames[outcome.record.road] = outcome.frames
    return RolloutResult(
        records=[o.record for o in outcomes],
        retries=[],
        env_seconds=sum(o.env_seconds for o in outcomes),
        policy_seconds=sum(o.policy_seconds for o in outcomes),
        wall_seconds=time.perf_counter() - start,
        frames=frames,
    )


def run_episodes(
    env_factory: Callable[[], Any],
    policy_factory: Callable[[], Policy],
    tasks: Sequence[EpisodeTask],
    executor: ExecutorConfig,
    progress: Callable[[int, int], None] | None = None,
) -> RolloutResult:
    """Run every task to its end through the executor; a crashed worker's episode is re-run."""
    init_fn = functools.partial(init_worker, env_factory, policy_factory)
    outcomes: list[EpisodeOutcome | None] = [None] * len(tasks)
    start = time.perf_counter()
    with run_tasks(init_fn, run_episode, list(tasks), executor) as task_run:
        for done, (index, outcome) in enumerate(task_run, start=1):
            outcomes[index] = outcome
            if progress is not None:
                progress(done, len(tasks))
        retry_log = [
            {
                "episode_index": r.task_index,
                "seed": tasks[r.task_index].seed,
                "attempt": r.attempt,
                "reason": r.reason,
            }
            for r in task_run.retries
        ]
    wall = time.perf_counter() - start
    missing = [i for i, o in enumerate(outcomes) if o is None]
    if missing:  # the executor yields every task or raises; this guards the counting promise
        raise RuntimeError(f"episodes {missing} produced no result")
    records = []
    frames: dict[str, dict[str, np.ndarray]] = {}
    for index, outcome in enumerate(outcomes):
        assert outcome is not None
        outcome.record.retries = sum(1 for r in retry_log if r["episode_index"] == index)
        records.append(outcome.record)
        if outcome.frames is not None and outcome.record.road not in frames:
            frames[outcome.record.road] = outcome.frames
    return RolloutResult(
        records=records,
        retries=retry_log,
        env_seconds=sum(o.env_seconds for o in outcomes if o),
        policy_seconds=sum(o.policy_seconds for o in outcomes if o),
        wall_seconds=wall,
        frames=frames,
    )
