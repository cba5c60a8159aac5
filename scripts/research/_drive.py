"""The research scripts' episode loop: a run or an expert driven step by step through validation
scenarios, every step handed back (what the evaluator's rollout keeps to itself: the observation
each action was taken on, the action, the next observation and the step's info)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from fusiondrive.envs.safe_drive import make_safe_drive_env
from fusiondrive.eval.evaluate import plan_episodes, resolve_target, setting_env_config, with_modalities
from fusiondrive.spec import VALIDATION_SEED_START


@dataclass
class Step:
    obs: dict[str, np.ndarray]  # what the action was taken on
    action: np.ndarray  # [2], as executed
    next_obs: dict[str, np.ndarray]
    info: dict[str, Any]


def drive(
    target: str,
    *,
    setting: str,
    roads: tuple[str, ...],
    episodes: int,
    density_factor: float | None = None,
    start_seed: int = VALIDATION_SEED_START,
    data: str | None = None,
    acting: dict[str, Any] | None = None,
    extra_modalities: tuple[str, ...] = (),
) -> Iterator[tuple[int, str, list[Step], Any]]:
    """``(seed, road, steps, policy)`` per episode, ``episodes`` of them over ``roads``; an episode
    ends where the evaluator's does, or at its first collision. ``extra_modalities``: observations
    to ask the environment for beyond the target's (shown, not given to a policy that does not
    read them)."""
    if start_seed < VALIDATION_SEED_START:
        raise SystemExit(f"--start-seed must be a validation seed (>= {VALIDATION_SEED_START})")
    info = resolve_target(target, data, None, acting or None)
    observed = with_modalities(info.env_config, extra_modalities)
    config = setting_env_config(observed, setting, roads, density_factor)
    env, policy = make_safe_drive_env(config), info.policy_factory()
    try:
        for seed, road in plan_episodes(start_seed, episodes, config["roads"]):
            obs, _ = env.reset(seed=seed, options={"road": road})
            policy.reset(1, envs=[env])
            steps: list[Step] = []
            done = False
            while not done:
                batch = {k: np.asarray(v)[None] for k, v in obs.items()}
                action = np.asarray(policy.act(batch), np.float32)[0]
                next_obs, reward, terminated, truncated, step_info = env.step(action)
                policy.observe(np.array([reward], np.float32), np.array([step_info["cost"]], np.float32))
                steps.append(Step(obs, action, next_obs, step_info))
                obs = next_obs
                done = terminated or truncated or bool(step_info["collision"])
            yield seed, road, steps, policy
    finally:
        env.close()
