"""``fusiondrive evaluate``: honest online evaluation of a trained run or an IDM expert.

Settings (the paper's two distribution shifts):
- ``policy-mismatch``: the dataset's own contexts (roads, traffic density and style, every env
  behaviour) on scenario seeds the dataset never saw;
- ``dynamics-mismatch``: the same, with traffic density ``DYNAMICS_DENSITY_FACTOR`` (1.5) times
  the dataset's.

Every requested episode runs to its end and is counted; seeds are ``start_seed ...
start_seed + episodes - 1``, episode ``i`` drives road ``roads[i % len(roads)]``. The output JSON
(``SCHEMA_VERSION``; documented in docs/evaluation.md) is written atomically.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import math
import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import fusiondrive
from fusiondrive import locks
from fusiondrive.envs import make_safe_drive_env
from fusiondrive.errors import Interrupted, UserError
from fusiondrive.eval.expert import EXPERT_PREFIX, make_expert_policy, parse_expert_target
from fusiondrive.eval.metrics import SAFETY_METRICS, aggregate
from fusiondrive.eval.rollout import (
    EpisodeTask,
    RolloutResult,
    run_episodes,
    run_episodes_in_process,
)
from fusiondrive.executor import BACKENDS, ExecutorConfig
from fusiondrive.fsio import WriteFailure, check_writable, describe, write_bytes_atomic
from fusiondrive.policy import DEFAULT_ENSEMBLE_ACTION, ENSEMBLE_ACTIONS, EnsemblePolicy, Policy
from fusiondrive.spec import CHECKPOINT_DIR, FINAL_CHECKPOINT

SCHEMA_VERSION = 1
SCHEMA_NAME = "fusiondrive.evaluation"
SETTINGS = ("policy-mismatch", "dynamics-mismatch")
DYNAMICS_DENSITY_FACTOR = 1.5
# load_policy(run_dir) loads the final weights; their hash identifies what was evaluated.
EVALUATED_CHECKPOINT = Path(CHECKPOINT_DIR) / FINAL_CHECKPOINT


@dataclass
class TargetInfo:
    """Everything evaluation needs to know about what it evaluates."""

    target: str
    kind: str  # "run" or "expert"
    method: str  # algorithm name, or "expert:<level>"
    training_seed: int | None
    env_config: dict[str, Any]  # the dataset's env config
    dataset_seeds: set[int]
    policy_factory: Callable[[], Policy]
    checkpoint_fingerprint: str | None = None
    dataset_fingerprint: str | None = None
    dataset_dir: str | None = None
    run_dir: str | None = None
    members: list[int] | None = None  # the ensemble members that act (None: a single model)
    ensemble_size: int = 1  # how many members the run has
    ensemble_action: str | None = None  # how the members' actions combine (None: a single model)
    acting: dict[str, Any] = field(default_factory=dict)  # evaluate --act overrides
    # An ensemble of independently trained runs (kind "ensemble"): each run's directory, training
    # seed and checkpoint fingerprint, in the order of the target's list.
    member_runs: list[dict[str, Any]] = field(default_factory=list)


# --------------------------------------------------------------------------------------------
# resolving the target


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _load_run_policy(
    run_dir: str, members: list[int] | None = None, acting: dict[str, Any] | None = None
) -> Policy:
    from fusiondrive.algos import load_policy

    policy, _ = load_policy(run_dir, device="cpu", members=members, acting=acting)
    return policy


def _load_run_ensemble_policy(
    run_dirs: list[str], rule: str, members: list[int] | None, acting: dict[str, Any] | None
) -> Policy:
    policy = EnsemblePolicy([_load_run_policy(run, None, acting) for run in run_dirs], rule)
    if members is not None:
        policy.select_members(members)
    return policy


def split_run_list(target: str) -> list[str] | None:
    """``RUN_A,RUN_B,...`` -> the run directories of an ensemble of runs; None for one target."""
    if "," not in target:
        return None
    runs = [part.strip() for part in target.split(",")]
    if any(not run for run in runs) or len(set(runs)) != len(runs):
        raise UserError(
            f"{target!r} is not a list of distinct run directories; write e.g. runs/a-s0,runs/a-s1,runs/a-s2"
        )
    return runs


def _resolve_run_ensemble(
    runs: list[str],
    data: str | None,
    members: list[int] | None,
    acting: dict[str, Any] | None,
    rule: str,
) -> TargetInfo:
    """An ensemble of independently trained runs acting as one (``EnsemblePolicy``)."""
    if rule not in ENSEMBLE_ACTIONS:
        raise UserError(f"unknown ensemble action {rule!r}; choose one of {', '.join(ENSEMBLE_ACTIONS)}")
    if any(parse_expert_target(run) is not None for run in runs):
        raise UserError(f"an ensemble is made of trained runs; {','.join(runs)} names an expert")
    infos = [resolve_target(run, data, None, acting) for run in runs]
    if len({info.dataset_fingerprint for info in infos}) > 1 or any(
        info.env_config != infos[0].env_config for info in infos
    ):
        raise UserError(
            "the runs of an ensemble must be trained on one dataset (the same fingerprint and env "
            "config), so they share the contexts and the seeds to avoid; "
            + ", ".join(f"{info.target}: {info.dataset_fingerprint}" for info in infos)
        )
    probe = _load_run_ensemble_policy(runs, rule, members, acting)  # checks --members now
    methods = sorted({info.method for info in infos})
    fingerprints = "".join(info.checkpoint_fingerprint or "" for info in infos)
    return TargetInfo(
        target=",".join(runs),
        kind="ensemble",
        method="+".join(methods),
        training_seed=None,
        env_config=dict(infos[0].env_config),
        dataset_seeds=set().union(*(info.dataset_seeds for info in infos)),
        policy_factory=functools.partial(_load_run_ensemble_policy, runs, rule, members, acting or None),
        checkpoint_fingerprint="sha256:" + hashlib.sha256(fingerprints.encode()).hexdigest(),
        dataset_fingerprint=infos[0].dataset_fingerprint,
        dataset_dir=infos[0].dataset_dir,
        members=list(probe.member_indices),
        ensemble_size=probe.ensemble_size,
        ensemble_action=rule,
        acting=dict(acting or {}),
        member_runs=[
            {"run_dir": info.run_dir, "method": info.method, "training_seed": info.training_seed,
             "checkpoint_fingerprint": info.checkpoint_fingerprint}
            for info in infos
        ],  # fmt: skip
    )


def with_modalities(env_config: dict[str, Any], extra: tuple[str, ...]) -> dict[str, Any]:
    """``env_config`` with the observation modalities ``extra`` added: what a policy reads beyond
    its data (``Policy.extra_modalities``, e.g. a guard's input). Observing changes no dynamics."""
    config = dict(env_config)
    config["modalities"] = [*config["modalities"], *(m for m in extra if m not in config["modalities"])]
    return config


def _dataset_contexts(data_dir: str) -> tuple[dict[str, Any], set[int], str]:
    from fusiondrive.data import OfflineDataset

    if not Path(data_dir).is_dir():
        raise UserError(
            f"dataset directory {data_dir!r} does not exist; pass the directory `fusiondrive collect` wrote"
        )
    dataset = OfflineDataset(data_dir)
    return dataset.env_config.to_dict(), {int(s) for s in dataset.scenario_seeds}, str(dataset.fingerprint)


def resolve_target(
    target: str,
    data: str | None = None,
    members: list[int] | None = None,
    acting: dict[str, Any] | None = None,
    ensemble_action: str = DEFAULT_ENSEMBLE_ACTION,
) -> TargetInfo:
    """A run directory, a comma-separated list of run directories (an ensemble of those runs,
    combined by ``ensemble_action``) or ``expert:<level>`` -> ``TargetInfo``; UserError on anything
    unusable. ``members`` picks the acting members of an ensemble (default: an ensemble run's
    calibration's, or all); ``acting`` overrides the runs' acting settings (``load_policy``)."""
    runs = split_run_list(target)
    if runs is not None:
        return _resolve_run_ensemble(runs, data, members, acting, ensemble_action)
    level = parse_expert_target(target)
    if level is not None and members is not None:
        raise UserError(f"--members selects members of an ensemble run; {target} is an expert")
    if level is not None and acting:
        raise UserError(f"--act sets how a trained run acts; {target} is an expert")
    if level is not None:
        if data is None:
            raise UserError(
                f"{target} has no dataset of its own; pass --data DIR to take the contexts and seeds from"
            )
        env_config, seeds, fingerprint = _dataset_contexts(data)
        return TargetInfo(
            target=target,
            kind="expert",
            method=EXPERT_PREFIX + level,
            training_seed=None,
            env_config=env_config,
            dataset_seeds=seeds,
            policy_factory=functools.partial(make_expert_policy, level),
            dataset_fingerprint=fingerprint,
            dataset_dir=str(data),
        )
    run_dir = Path(target)
    if not run_dir.is_dir():
        raise UserError(
            f"run directory {target!r} does not exist; pass a training run directory or expert:<level>"
        )
    # Load once here so a broken checkpoint is a one-line error before any worker starts.
    try:
        from fusiondrive.algos import load_policy

        policy, run_info = load_policy(str(run_dir), device="cpu", members=members, acting=acting)
    except UserError:
        raise
    except (OSError, RuntimeError, KeyError, EOFError, ValueError) as err:
        raise UserError(f"cannot load the policy of run {target!r}: {type(err).__name__}: {err}") from err
    dataset_seeds = {int(s) for s in run_info.scenario_seeds}
    if data is not None:  # a dataset given explicitly adds its seeds to the ones to avoid
        _, extra_seeds, _ = _dataset_contexts(data)
        dataset_seeds |= extra_seeds
    return TargetInfo(
        target=str(run_dir),
        kind="run",
        method=run_info.algo,
        training_seed=int(run_info.seed),
        env_config=with_modalities(run_info.env_config, policy.extra_modalities),
        dataset_seeds=dataset_seeds,
        policy_factory=functools.partial(_load_run_policy, str(run_dir), members, acting or None),
        checkpoint_fingerprint=f"sha256:{_sha256(run_dir / EVALUATED_CHECKPOINT)}",
        dataset_fingerprint=run_info.dataset_fingerprint,
        dataset_dir=run_info.dataset_path,
        run_dir=str(run_dir),
        members=None if policy.member_indices is None else list(policy.member_indices),
        ensemble_size=policy.ensemble_size,
        ensemble_action=policy.ensemble_action,
        acting=dict(acting or {}),
    )


# --------------------------------------------------------------------------------------------
# settings, seeds, episode plan


def parse_members(text: str | None) -> list[int] | None:
    """``--members 0,2`` -> ``[0, 2]`` (range checks happen against the run's ensemble)."""
    if text is None:
        return None
    try:
        return [int(part) for part in text.split(",")]
    except ValueError:
        raise UserError(
            f"--members {text!r} is not a comma-separated list of member indices, e.g. 0,2"
        ) from None


def parse_roads(roads: str | Sequence[str] | None) -> tuple[str, ...] | None:
    if roads is None:
        return None
    names = [r.strip() for r in roads.split(",")] if isinstance(roads, str) else [str(r) for r in roads]
    if not any(names):
        raise UserError("--roads is empty; give a comma-separated list such as straight,roundabout")
    if not all(names):
        raise UserError(
            f"--roads {roads!r} has an empty name; give a comma-separated list such as straight,curve"
        )
    from fusiondrive.envs.config import road_blocks

    for name in names:
        road_blocks(name)
    return tuple(names)


def density_factor_of(setting: str, density_factor: float | None) -> float:
    """The traffic-density multiplier of a setting; ``density_factor`` overrides dynamics-mismatch's 1.5."""
    if density_factor is None:
        return DYNAMICS_DENSITY_FACTOR if setting == "dynamics-mismatch" else 1.0
    if setting != "dynamics-mismatch":
        raise UserError(
            f"--density-factor changes the traffic, so it needs --setting dynamics-mismatch, not {setting!r}"
        )
    if isinstance(density_factor, bool) or not math.isfinite(float(density_factor)) or density_factor <= 0:
        raise UserError(f"--density-factor must be a positive number, got {density_factor!r}")
    return float(density_factor)


def setting_env_config(
    base: dict[str, Any], setting: str, roads: tuple[str, ...] | None, density_factor: float | None = None
) -> dict[str, Any]:
    """The env config of a setting, from the dataset's env config."""
    if setting not in SETTINGS:
        raise UserError(f"unknown setting {setting!r}; choose one of {', '.join(SETTINGS)}")
    factor = density_factor_of(setting, density_factor)
    config = dict(base)
    dataset_roads = tuple(base["roads"])
    if roads is not None:
        if setting == "policy-mismatch":
            unseen = [r for r in roads if r not in dataset_roads]
            if unseen:
                raise UserError(
                    f"policy-mismatch keeps the dataset's contexts, but roads {unseen} are not in the "
                    f"dataset ({', '.join(dataset_roads)}); drop them or use --setting dynamics-mismatch"
                )
        config["roads"] = list(roads)
    if setting == "dynamics-mismatch":
        config["traffic_density"] = float(base["traffic_density"]) * factor
    from fusiondrive.envs.config import MAX_TRAFFIC_DENSITY, EnvConfig

    if setting == "dynamics-mismatch" and config["traffic_density"] > MAX_TRAFFIC_DENSITY:
        raise UserError(
            f"dynamics-mismatch traffic_density {config['traffic_density']:.3g} is {factor:g}x the dataset's "
            f"{float(base['traffic_density']):.3g} and above the maximum {MAX_TRAFFIC_DENSITY:g}; use a "
            f"dataset collected at density <= {MAX_TRAFFIC_DENSITY / factor:.3g}"
        )
    return EnvConfig.from_dict(config).to_dict()  # validates (e.g. density <= 1)


def plan_episodes(start_seed: int, episodes: int, roads: Sequence[str]) -> list[tuple[int, str]]:
    """Seeds ``start_seed..start_seed+episodes-1``; roads cycled so each gets an equal share (±1)."""
    check_episode_counts(episodes, start_seed)
    return [(start_seed + i, roads[i % len(roads)]) for i in range(episodes)]


def check_episode_counts(episodes: int, start_seed: int) -> None:
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes <= 0:
        raise UserError(f"--episodes must be a positive integer, got {episodes!r}")
    if isinstance(start_seed, bool) or not isinstance(start_seed, int) or start_seed < 0:
        raise UserError(f"--start-seed must be a non-negative integer, got {start_seed!r}")


def check_seed_overlap(seeds: Sequence[int], dataset_seeds: set[int], allow_overlap: bool) -> list[int]:
    """The evaluation seeds the dataset also holds; UserError unless ``allow_overlap``."""
    overlap = sorted(set(seeds) & dataset_seeds)
    if overlap and not allow_overlap:
        free = max(dataset_seeds) + 1 if dataset_seeds else 0
        shown = ", ".join(map(str, overlap[:5])) + (" ..." if len(overlap) > 5 else "")
        raise UserError(
            f"{len(overlap)} evaluation seeds are in the training dataset ({shown}); evaluation must use new "
            f"scenarios: pass --start-seed {free} or higher (or --allow-seed-overlap, which is recorded)"
        )
    return overlap


# --------------------------------------------------------------------------------------------
# output


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary file next to ``path`` and rename it over: never a half-written file."""
    write_bytes_atomic(path, data)


def _save_fallback(data: bytes, out_path: Path) -> Path | None:
    """Results that could not be written to ``out_path`` go to the temp directory, if anything can."""
    for directory in (Path(tempfile.gettempdir()), Path.home()):
        candidate = directory / f"fusiondrive-rescued-{os.getpid()}-{out_path.name}"
        try:
            write_bytes_atomic(candidate, data)
        except (OSError, UserError):
            continue
        return candidate
    return None


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        return _json_safe(value.item())
    return value


def recorded_calibration(info: TargetInfo) -> dict[str, Any] | None:
    """What an evaluation at the run's default budget records of ``RUN/calibration.json``."""
    if info.kind != "run" or info.run_dir is None:
        return None
    from fusiondrive.algos.runs import read_calibration

    found = read_calibration(info.run_dir)
    if found is None:
        return None
    keys = ("cost_budget", "members", "screened_members", "rule", "seeds", "command")
    return {k: found[k] for k in keys if k in found}


def default_out_path(info: TargetInfo, setting: str, start_seed: int, episodes: int) -> Path:
    name = f"{setting}_seed{start_seed}_n{episodes}.json"
    if info.run_dir is not None:
        return Path(info.run_dir) / "eval" / name
    if info.kind == "ensemble":  # named by its members' weights, so two ensembles never share a file
        digest = (info.checkpoint_fingerprint or "").removeprefix("sha256:")[:12]
        return Path("evals") / f"{info.method}-ensemble-{digest}" / name
    return Path("evals") / info.method.replace(":", "-") / name


def _command(
    target: str,
    setting: str,
    episodes: int,
    start_seed: int,
    roads: tuple[str, ...] | None,
    workers: int,
    backend: str,
    address: str | None,
    target_return: float | None,
    cost_budget: float | None,
    data: str | None,
    out: Path,
    allow_seed_overlap: bool,
    record_frames: bool,
    density_factor: float | None = None,
    members: list[int] | None = None,
    acting: dict[str, Any] | None = None,
    ensemble_action: str | None = None,
) -> str:
    parts = [
        "fusiondrive",
        "evaluate",
        target,
        "--setting",
        setting,
        "--episodes",
        str(episodes),
        "--start-seed",
        str(start_seed),
        "--workers",
        str(workers),
        "--backend",
        backend,
    ]
    optional = {
        "--roads": ",".join(roads) if roads else None,
        "--address": address,
        "--target-return": target_return,
        "--cost-budget": cost_budget,
        "--data": data,
        "--density-factor": density_factor,
        "--members": ",".join(str(m) for m in members) if members is not None else None,
        "--ensemble-action": ensemble_action,
    }
    for flag, value in optional.items():
        if value is not None:
            parts += [flag, str(value)]
    for key, value in (acting or {}).items():
        parts += ["--act", f"{key}={'null' if value is None else value}"]
    if allow_seed_overlap:
        parts.append("--allow-seed-overlap")
    if record_frames:
        parts.append("--record-frames")
    parts += ["--out", str(out)]
    return " ".join(parts)


def format_summary(result: dict[str, Any]) -> str:
    """A plain-text table: one row per road, then all roads."""
    config = result["config"]
    header = f"{'road':<18}{'eps':>5}{'reward':>16}{'cost':>14}{'success':>9}" + "".join(
        f"{m:>6}" for m in SAFETY_METRICS
    )
    lines = [
        f"{config['method']} | {config['setting']} | density {config['traffic_density']:.3g} | "
        f"seeds {config['seeds'][0]}..{config['seeds'][-1]}",
        header,
        "-" * len(header),
    ]

    def row(name: str, agg: dict[str, Any]) -> str:
        reward, cost = agg["reward"], agg["cost"]
        return (
            f"{name:<18}{agg['episodes']:>5}{reward['mean']:>9.2f}±{reward['std']:<6.2f}"
            f"{cost['mean']:>7.2f}±{cost['std']:<6.2f}{agg['success_rate']['mean']:>9.2f}"
            + "".join(f"{agg['safety'][m]:>6.2f}" for m in SAFETY_METRICS)
        )

    for road, agg in result["aggregates"]["per_road"].items():
        lines.append(row(road, agg))
    lines.append(row("all", result["aggregates"]["overall"]))
    tp = result["throughput"]
    lines.append(
        f"throughput: {tp['env_steps_per_s']:.1f} env steps/s over {tp['workers']} workers "
        f"({tp['sim_steps_per_s_per_worker']:.1f} sim steps/s per worker), "
        f"policy {tp['policy_ms_per_step']:.2f} ms/step"
    )
    if result["retries"]:
        lines.append(
            f"retries: {len(result['retries'])} episodes re-run after a worker crash (see 'retries')"
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# the entry point


def evaluate(*args: Any, **kwargs: Any) -> dict[str, Any]:
    """Evaluate ``target`` in ``setting``; write and return the output dict (see ``_evaluate``).

    The output path is locked (one writer) and probed for writability before the first episode;
    Ctrl-C ends with ``Interrupted`` (exit 130) and writes nothing.
    """
    with contextlib.ExitStack() as output_guard:
        try:
            return _evaluate(*args, _output_guard=output_guard, **kwargs)
        except KeyboardInterrupt:
            raise Interrupted(
                "evaluation stopped; nothing was written (an evaluation is written whole, once every "
                "episode has finished); re-run the same command to evaluate again"
            ) from None


def _evaluate(
    target: str,
    setting: str,
    episodes: int,
    start_seed: int,
    roads: str | Sequence[str] | None = None,
    workers: int = 1,
    backend: str = "local",
    target_return: float | None = None,
    cost_budget: float | None = None,
    out: str | Path | None = None,
    *,
    address: str | None = None,
    data: str | None = None,
    allow_seed_overlap: bool = False,
    record_frames: bool = False,
    density_factor: float | None = None,
    members: list[int] | None = None,
    acting: dict[str, Any] | None = None,
    ensemble_action: str = DEFAULT_ENSEMBLE_ACTION,
    in_process: bool = False,
    env_factory: Callable[[dict[str, Any]], Any] = make_safe_drive_env,
    target_info: TargetInfo | None = None,
    max_retries: int = 2,
    verbose: bool = True,
    on_progress: Callable[[int, int], None] | None = None,
    _output_guard: contextlib.ExitStack | None = None,
) -> dict[str, Any]:
    """Evaluate ``target`` in ``setting``; write and return the output dict.

    ``target_info`` and ``env_factory`` replace target resolution and the simulator (tests).
    ``in_process`` drives the episodes one after another in this process (``workers`` must be 1;
    the simulator is closed at the end): the same records without a worker's start-up.
    ``on_progress(done, total)`` is called with the episodes finished after each one.
    """
    if setting not in SETTINGS:
        raise UserError(f"unknown setting {setting!r}; choose one of {', '.join(SETTINGS)}")
    if backend not in BACKENDS:
        raise UserError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if backend == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise UserError("--backend ray needs Ray, which is not installed; pip install 'fusiondrive[ray]'")
    executor = ExecutorConfig(backend=backend, workers=workers, address=address, max_retries=max_retries)
    executor.validate()
    if in_process and (workers != 1 or backend != "local"):
        raise UserError("in-process evaluation runs one simulator here: use workers=1 and the local backend")
    check_episode_counts(episodes, start_seed)
    road_list = parse_roads(roads)
    info = target_info or resolve_target(target, data, members, acting, ensemble_action)
    env_config = setting_env_config(info.env_config, setting, road_list, density_factor)
    plan = plan_episodes(start_seed, episodes, env_config["roads"])
    seeds = [seed for seed, _ in plan]
    overlap = check_seed_overlap(seeds, info.dataset_seeds, allow_seed_overlap)
    policy_modalities = tuple(env_config["modalities"])
    if record_frames:
        # Rendering the BEV changes no dynamics; the policy keeps seeing only its own modalities.
        env_config = with_modalities(env_config, ("bev",))
    out_path = Path(out) if out is not None else default_out_path(info, setting, start_seed, episodes)
    if out_path.suffix != ".json":
        raise UserError(f"--out must name a .json file, got {str(out_path)!r}")
    if out_path.is_dir():
        raise UserError(f"--out {out_path} is a directory; name a .json file")
    if _output_guard is not None:  # one writer per output, and fail now rather than after every episode
        _output_guard.enter_context(locks.hold(out_path, "evaluate"))
    check_writable(out_path.parent, "the directory of --out")

    horizon = int(env_config["horizon"])
    tasks = [
        EpisodeTask(
            seed,
            road,
            horizon,
            target_return,
            cost_budget,
            record_frames=record_frames,
            policy_modalities=policy_modalities,
        )
        for seed, road in plan
    ]
    def progress(done: int, total: int) -> None:
        if verbose:
            print(f"\r  episodes {done}/{total}", end="\n" if done == total else "", flush=True)
        if on_progress is not None:
            on_progress(done, total)

    if in_process:  # one simulator in this process, no worker start-up (a study job runs many of these)
        rollout: RolloutResult = run_episodes_in_process(
            functools.partial(env_factory, env_config), info.policy_factory, tasks, progress
        )
    else:
        rollout = run_episodes(
            functools.partial(env_factory, env_config), info.policy_factory, tasks, executor, progress
        )
    steps = rollout.steps
    frames_path = out_path.with_name(out_path.stem + ".frames.npz") if rollout.frames else None
    config = {
        "target": info.target,
        "kind": info.kind,
        "method": info.method,
        "training_seed": info.training_seed,
        "run_dir": info.run_dir,
        "checkpoint_fingerprint": info.checkpoint_fingerprint,
        "dataset_fingerprint": info.dataset_fingerprint,
        "dataset_dir": info.dataset_dir,
        "setting": setting,
        "density_factor": density_factor_of(setting, density_factor),
        "dataset_traffic_density": float(info.env_config["traffic_density"]),
        "traffic_density": float(env_config["traffic_density"]),
        "roads": list(env_config["roads"]),
        "episodes": episodes,
        "start_seed": start_seed,
        "seeds": seeds,
        "seed_overlap_allowed": allow_seed_overlap,
        "overlapping_seeds": overlap,
        "target_return": target_return,
        "cost_budget": cost_budget,
        # The run's own default C0 when --cost-budget is not given (fusiondrive calibrate).
        "calibration": recorded_calibration(info) if cost_budget is None else None,
        # The ensemble members that acted: --members, else the calibration's, else all.
        "members": info.members,
        # How an ensemble combined its members' actions (FusionConfig.ensemble_action; None: one model).
        "ensemble_action": info.ensemble_action,
        # Acting settings this evaluation overrode (evaluate --act; empty: the run's own).
        "acting": info.acting,
        # An ensemble of runs: each member run (directory, method, training seed, checkpoint).
        "member_runs": info.member_runs,
        "horizon": horizon,
        "env_config": env_config,
        "backend": backend,
        "workers": workers,
        "address": address,
        "package_version": fusiondrive.__version__,
        "command": _command(
            info.method if info.kind == "expert" else info.target,
            setting,
            episodes,
            start_seed,
            road_list,
            workers,
            backend,
            address,
            target_return,
            cost_budget,
            data,
            out_path,
            allow_seed_overlap,
            record_frames,
            density_factor,
            members,
            info.acting,
            info.ensemble_action if info.kind == "ensemble" else None,
        ),
        "frames_file": frames_path.name if frames_path else None,
        "policy_modalities": list(policy_modalities),
    }
    result = {
        "schema": SCHEMA_NAME,
        "schema_version": SCHEMA_VERSION,
        "config": config,
        "episodes": [r.to_dict() for r in rollout.records],
        "aggregates": aggregate(rollout.records, horizon),
        "retries": rollout.retries,
        "throughput": {
            "workers": workers,
            "env_steps": steps,
            "wall_seconds": rollout.wall_seconds,
            "env_steps_per_s": steps / rollout.wall_seconds if rollout.wall_seconds > 0 else 0.0,
            "sim_steps_per_s_per_worker": steps / rollout.env_seconds if rollout.env_seconds > 0 else 0.0,
            # Simulator + policy time only: what a worker sustains once started.
            "loop_steps_per_s_per_worker": steps / (rollout.env_seconds + rollout.policy_seconds)
            if rollout.env_seconds + rollout.policy_seconds > 0
            else 0.0,
            "policy_ms_per_step": 1000.0 * rollout.policy_seconds / steps if steps else 0.0,
            "policy_fraction": rollout.policy_seconds / (rollout.policy_seconds + rollout.env_seconds)
            if rollout.env_seconds + rollout.policy_seconds > 0
            else 0.0,
        },
    }
    payload = (json.dumps(_json_safe(result), indent=1) + "\n").encode()
    try:
        if frames_path is not None:
            arrays = {
                f"{road}/{key}": value for road, fr in rollout.frames.items() for key, value in fr.items()
            }
            import io

            buffer = io.BytesIO()
            np.savez_compressed(buffer, **arrays)
            atomic_write_bytes(frames_path, buffer.getvalue())
        atomic_write_bytes(out_path, payload)
    except (WriteFailure, OSError) as err:
        # Late failure (disk filled up during the run): keep the results somewhere and say where.
        rescued = _save_fallback(payload, out_path)
        where = (
            f"the results were saved to {rescued}" if rescued else "the results could not be saved anywhere"
        )
        raise WriteFailure(f"cannot write {out_path} ({describe(err, out_path)}); {where}") from err
    result["out"] = str(out_path)
    if verbose:
        print(format_summary(result))
        print(f"wrote {out_path}")
    return result


def load_evaluation(path: str | Path) -> dict[str, Any]:
    """Read an evaluation JSON; UserError if it is not one."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise UserError(f"cannot read evaluation file {str(path)!r}: {err}") from err
    if not isinstance(data, dict) or data.get("schema") != SCHEMA_NAME:
        raise UserError(f"{str(path)!r} is not a fusiondrive evaluation output (no schema {SCHEMA_NAME!r})")
    data["path"] = str(path)
    return data


__all__ = [
    "DYNAMICS_DENSITY_FACTOR",
    "SCHEMA_VERSION",
    "SETTINGS",
    "TargetInfo",
    "check_seed_overlap",
    "evaluate",
    "load_evaluation",
    "plan_episodes",
    "resolve_target",
    "setting_env_config",
]
