"""Evaluation throughput against raw simulator stepping, measured side by side in one run.

    .venv/bin/python benchmarks/eval_throughput.py [--run RUN_DIR [--act KEY=VALUE]] [--episodes 6]
        [--workers 2] [--expert cautious]

1. raw: one SafeDriveEnv in this process, a constant action, no policy: the simulator's ceiling;
2. evaluation with the IDM expert through the executor (1 worker, then --workers workers);
3. with --run, evaluation of that trained policy on the same scenarios and env config (the run's
   own, on --roads), right after the expert's at each worker count, and the ratio of the two
   (``--act`` sets an acting setting, e.g. ``speed_guard_margin_kph=1``, to time it).
Prints, for each: wall-clock steps/s (including worker start-up) and its ratio to raw stepping,
per-worker loop steps/s (simulator + policy, start-up excluded), simulator-only steps/s,
policy ms/step and the start-up seconds (wall time not spent stepping or acting, per worker).
Nothing is written to disk.
"""

from __future__ import annotations

import argparse
import functools
import time

import numpy as np

from fusiondrive.envs import EnvConfig, SafeDriveEnv, make_safe_drive_env
from fusiondrive.eval.expert import make_expert_policy
from fusiondrive.eval.rollout import EpisodeTask, run_episodes
from fusiondrive.executor import ExecutorConfig
from fusiondrive.spec import EVAL_SEED_START


def raw_steps_per_second(config: EnvConfig, steps: int) -> float:
    env = SafeDriveEnv(config)
    try:
        done, seed, count = True, EVAL_SEED_START, 0
        start = time.perf_counter()
        while count < steps:
            if done:
                env.reset(seed=seed)
                seed += 1
            _, _, terminated, truncated, _ = env.step(np.array([0.0, 0.3], dtype=np.float32))
            done = terminated or truncated
            count += 1
        return count / (time.perf_counter() - start)
    finally:
        env.close()


def evaluation(config: EnvConfig, policy_factory, episodes: int, workers: int) -> dict[str, float]:
    tasks = [
        EpisodeTask(EVAL_SEED_START + i, config.roads[i % len(config.roads)], config.horizon)
        for i in range(episodes)
    ]
    env_factory = functools.partial(make_safe_drive_env, config.to_dict())
    result = run_episodes(env_factory, policy_factory, tasks, ExecutorConfig(workers=workers))
    return {
        "steps_per_s": result.steps / result.wall_seconds,
        "sim_steps_per_s": result.steps / result.env_seconds,
        # Per worker, excluding worker start-up (simulator construction, checkpoint loading).
        "loop_steps_per_s": result.steps / (result.env_seconds + result.policy_seconds),
        "policy_ms_per_step": 1000 * result.policy_seconds / result.steps,
        "startup_s": max(0.0, result.wall_seconds - (result.env_seconds + result.policy_seconds) / workers),
        "steps": result.steps,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--run", help="a trained run directory to evaluate against the expert")
    parser.add_argument("--act", action="append", default=[], help="acting setting KEY=VALUE of --run")
    parser.add_argument("--expert", default="cautious", help="the IDM expert level to compare with")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--roads", default="straight,curve,roundabout")
    parser.add_argument("--horizon", type=int, default=300)
    parser.add_argument("--raw-steps", type=int, default=1500)
    args = parser.parse_args()

    overrides = {"roads": list(args.roads.split(",")), "horizon": args.horizon}
    info = None
    if args.run:
        from fusiondrive.algos.presets import parse_overrides
        from fusiondrive.algos.runs import read_run_info
        from fusiondrive.eval.evaluate import _load_run_policy

        info = read_run_info(args.run)
        config = EnvConfig.from_dict({**info.env_config, **overrides})
        run_policy = functools.partial(_load_run_policy, args.run, None, parse_overrides(args.act, "--act"))
    else:
        config = EnvConfig(
            roads=tuple(overrides["roads"]), horizon=args.horizon, modalities=("state", "lidar")
        )
    raw = raw_steps_per_second(config, args.raw_steps)
    print(
        f"{'what':<48}{'steps/s':>10}{'x raw':>8}{'loop steps/s':>14}"
        f"{'sim-only steps/s':>18}{'policy ms/step':>16}{'start-up s':>12}",
        flush=True,
    )

    def show(name: str, stats: dict[str, float]) -> None:
        print(
            f"{name:<48}{stats['steps_per_s']:>10.1f}{stats['steps_per_s'] / raw:>8.2f}"
            f"{stats['loop_steps_per_s']:>14.1f}{stats['sim_steps_per_s']:>18.1f}"
            f"{stats['policy_ms_per_step']:>16.2f}{stats['startup_s']:>12.1f}",
            flush=True,
        )

    show(
        "raw simulator, 1 process, no policy",
        {
            "steps_per_s": raw,
            "loop_steps_per_s": raw,
            "sim_steps_per_s": raw,
            "policy_ms_per_step": 0,
            "startup_s": 0,
        },
    )
    expert = functools.partial(make_expert_policy, args.expert)
    for workers in sorted({1, args.workers}):
        baseline = evaluation(config, expert, args.episodes, workers)
        show(f"evaluate expert:{args.expert}, {workers} worker(s)", baseline)
        if info is not None:
            stats = evaluation(config, run_policy, args.episodes, workers)
            acting = f" ({', '.join(args.act)})" if args.act else ""
            show(f"evaluate {info.algo} run{acting}, {workers} worker(s)", stats)
            print(f"  {info.algo} / expert steps/s: {stats['steps_per_s'] / baseline['steps_per_s']:.2f}")


if __name__ == "__main__":
    main()
