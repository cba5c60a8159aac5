"""The one training loop for every algorithm (docs/training.md).

``train`` builds the algorithm's config (presets.py), opens the dataset, draws each step's
minibatch indices as a pure function of ``(seed, step)`` (so the sampling state of the
DataLoader is just the step counter, and resuming replays exactly the batches an uninterrupted
run would see), calls ``Algorithm.update``, logs every returned term to JSONL and TensorBoard,
and writes atomic checkpoints. A non-finite loss stops the run with a message naming the step
and the term; the last checkpoint on disk is from before it.

The config's type picks the sampler: a ``SequenceConfig`` (fields ``context_length``,
``reward_scale``, ``cost_scale``) builds the ``SequenceSampler``, a ``TransitionConfig`` the
``TransitionSampler``. An algorithm may override ``select_episodes(dataset, config, episodes)
-> episodes`` to restrict its training episodes (e.g. safe-only behaviour cloning) and
``validation_losses(batch) -> dict`` to report a held-out loss; the base class's defaults keep
every episode and report none. Each step's batch is built at once by the sampler
(``sampler.batch(indices)``, array indexing rather than one window at a time and a collate) and
becomes the sampler's typed batch (``data.batch``: ``SequenceBatch`` / ``TransitionBatch``),
moved to the training device once, before the algorithm sees it.
"""

from __future__ import annotations

import inspect
import json
import math
import random
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from fusiondrive import __version__, locks
from fusiondrive.algos import runs
from fusiondrive.algos.base import AlgoConfig, Algorithm, SequenceConfig, TransitionConfig
from fusiondrive.algos.presets import build_config, config_from_dict, config_to_dict
from fusiondrive.algos.registry import AlgoEntry, get_algorithm
from fusiondrive.data.info import verify_dataset
from fusiondrive.errors import Interrupted, UserError
from fusiondrive.interrupts import StopRequest, ignore_sigint
from fusiondrive.spec import (
    CHECKPOINT_DIR,
    FINAL_CHECKPOINT,
    LAST_CHECKPOINT,
    METRICS_FILE,
    RUN_FILE,
    TB_DIR,
    DataSpec,
    manifest_cost_limit,
)

VALIDATION_BATCHES = 4


class StepBatchSampler(Sampler[list[int]]):
    """Yields the minibatch indices of steps ``start..end-1``; step ``k``'s batch depends only on
    ``(seed, k)``, never on how many batches were drawn before (resume-exact)."""

    def __init__(
        self,
        num_items: int,
        batch_size: int,
        seed: int,
        start_step: int,
        end_step: int,
        weights: np.ndarray | None = None,
    ):
        self.num_items, self.batch_size = num_items, batch_size
        self.seed, self.start_step, self.end_step = seed, start_step, end_step
        self.cumulative = None
        if weights is not None:
            weights = np.asarray(weights, dtype=np.float64)
            if weights.shape != (num_items,) or not np.all(np.isfinite(weights)) or weights.min() < 0:
                raise ValueError("sampling weights must be finite, non-negative, one per item")
            self.cumulative = np.cumsum(weights) / weights.sum()

    def indices(self, step: int) -> list[int]:
        rng = np.random.default_rng([self.seed, step])
        if self.cumulative is None:
            return rng.integers(0, self.num_items, size=self.batch_size).tolist()
        draws = np.searchsorted(self.cumulative, rng.random(self.batch_size), side="right")
        return np.minimum(draws, self.num_items - 1).tolist()

    def __iter__(self) -> Iterator[list[int]]:
        for step in range(self.start_step, self.end_step):
            yield self.indices(step)

    def __len__(self) -> int:
        return max(0, self.end_step - self.start_step)


def open_dataset(data_dir: str | Path | Any) -> Any:
    """A dataset directory -> ``OfflineDataset``; an already opened dataset passes through."""
    if hasattr(data_dir, "fingerprint") and hasattr(data_dir, "modalities"):
        return data_dir
    from fusiondrive.data import OfflineDataset

    return OfflineDataset(Path(data_dir))


def build_sampler(dataset: Any, algo_cls: type[Algorithm], config: AlgoConfig, episodes: np.ndarray | None):
    from fusiondrive import data

    episode_filter = None if episodes is None else [int(e) for e in episodes]
    if isinstance(config, SequenceConfig):
        return data.SequenceSampler(
            dataset,
            horizon=config.context_length,
            modalities=tuple(config.modalities),
            reward_scale=config.reward_scale,
            cost_scale=config.cost_scale,
            episode_filter=episode_filter,
            episode_fields=algo_cls.episode_fields(dataset, config),
        )
    if isinstance(config, TransitionConfig):
        return data.TransitionSampler(
            dataset, modalities=tuple(config.modalities), episode_filter=episode_filter
        )
    raise TypeError(f"{type(config).__name__} must subclass SequenceConfig or TransitionConfig")


def run_samplers(
    dataset: Any, entry: AlgoEntry, config: AlgoConfig, val_eps: np.ndarray
) -> tuple[Any, Any | None]:
    """A run's ``(training sampler, held-out sampler or None)``: it trains on every episode not
    held out, as the algorithm's ``select_episodes`` keeps them, and validates on ``val_eps``."""
    base = np.setdiff1d(np.arange(dataset.num_episodes), val_eps)
    train_eps = np.asarray(entry.cls.select_episodes(dataset, config, base), dtype=np.int64)
    if len(train_eps) == 0:
        raise UserError(f"{entry.name} selects no training episodes from this dataset; collect more data")
    train_set = build_sampler(dataset, entry.cls, config, train_eps)
    val_set = build_sampler(dataset, entry.cls, config, val_eps) if len(val_eps) else None
    return train_set, val_set


def item_weights(
    dataset: Any, algo_cls: type[Algorithm], config: AlgoConfig, sampler: Any
) -> np.ndarray | None:
    """The sampling weight of each of ``sampler``'s items (None: uniform) from the algorithm's
    per-episode ``sample_weights``: each item is one step (window end) of the sampler's
    episodes, in ``sampler.episodes`` order."""
    episode_weights = algo_cls.sample_weights(dataset, config, sampler.episodes)
    if episode_weights is None:
        return None
    return np.repeat(episode_weights, dataset.episode_lengths[sampler.episodes])


def timesteps_per_update(algo_cls: type[Algorithm], config: AlgoConfig) -> int:
    per_item = config.context_length if isinstance(config, SequenceConfig) else 1
    return config.batch_size * per_item


def rng_state() -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"].cpu())
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _check_finite(metrics: dict[str, float], step: int, run_dir: Path) -> None:
    for term, value in metrics.items():
        if not math.isfinite(value):
            raise UserError(
                f"loss term {term!r} became {value} at step {step}; stopped, the last good checkpoint is "
                f"{run_dir / CHECKPOINT_DIR / LAST_CHECKPOINT} (checkpoints are only written "
                "with finite weights; lower the lr or check the data, then --resume)"
            )


def _prepare_run_dir(out_dir: Path, resume: bool) -> None:
    has_run = (out_dir / RUN_FILE).is_file()
    if resume and not has_run:
        raise UserError(f"--resume given but {out_dir} holds no run ({RUN_FILE} missing); drop --resume")
    if not resume and has_run:
        raise UserError(
            f"{out_dir} already holds a run; pass --resume to continue it or choose another --out"
        )
    if not resume and out_dir.exists() and any(out_dir.iterdir()):
        raise UserError(f"{out_dir} exists and is not empty; choose an empty or new --out directory")


def _truncate_metrics(path: Path, last_step: int) -> None:
    """On resume, drop log lines past the checkpoint so the log matches one uninterrupted run."""
    if not path.is_file():
        return
    kept = [line for line in path.read_text().splitlines() if line and json.loads(line)["step"] <= last_step]
    path.write_text("".join(line + "\n" for line in kept))


def _run_record(
    entry: AlgoEntry,
    config: AlgoConfig,
    preset: str,
    seed: int,
    spec: DataSpec,
    dataset: Any,
    val_eps: np.ndarray,
) -> dict[str, Any]:
    env_config = dataset.manifest.get("env_config") if hasattr(dataset, "manifest") else None
    if env_config is None:
        env_config = dataset.env_config.to_dict()
    return {
        "schema_version": runs.RUN_SCHEMA_VERSION,
        "fusiondrive_version": __version__,
        "algo": entry.name,
        "algo_class": entry.cls.__name__,
        "description": entry.description,
        "config": config_to_dict(config),
        "preset": preset,
        "seed": seed,
        "data_spec": spec.to_dict(),
        "validation_episodes": [int(e) for e in val_eps],
        "dataset": {
            # Absolute, so the run can be read from any directory (with the fingerprint to check it).
            "path": str(Path(getattr(dataset, "path", "")).resolve()) if hasattr(dataset, "path") else "",
            "fingerprint": dataset.fingerprint,
            "env_config": env_config,
            "scenario_seeds": sorted(int(s) for s in dataset.scenario_seeds),
            "num_episodes": int(dataset.num_episodes),
            "num_steps": int(dataset.num_steps),
        },
    }


def check_train_flags(
    log_every: int, checkpoint_every: int, num_workers: int, val_fraction: float, val_every: int
) -> None:
    """The loop's own flags, checked before anything is written."""
    for flag, value, low in (
        ("--log-every", log_every, 1),
        ("--checkpoint-every", checkpoint_every, 1),
        ("--workers", num_workers, 0),
        ("--val-every", val_every, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise UserError(f"{flag} must be an integer >= {low}, got {value!r}")
    if not (isinstance(val_fraction, (int, float)) and 0.0 <= float(val_fraction) < 1.0):
        raise UserError(f"--val-fraction must be in [0, 1), got {val_fraction!r}")


def train(*args: Any, **kwargs: Any) -> Path:
    """Train algorithm ``name`` on the dataset at ``data_dir`` into ``out_dir`` (see ``_train``).

    Holds the writer lock of ``out_dir`` for the whole run. If the run fails or is interrupted
    before its first checkpoint, a directory this call created is removed again. Ctrl-C or
    SIGTERM lets the current update finish, writes ``last.pt`` at that step and ends with
    ``Interrupted`` (exit 130) saying which step is kept and how to resume.
    """
    bound = inspect.signature(_train).bind(*args, **kwargs)
    bound.apply_defaults()
    a = bound.arguments
    check_train_flags(
        a["log_every"], a["checkpoint_every"], a["num_workers"], a["val_fraction"], a["val_every"]
    )
    out_dir = Path(a["out_dir"])
    with locks.hold(out_dir, "train"):
        existed = out_dir.exists()
        last = out_dir / CHECKPOINT_DIR / LAST_CHECKPOINT
        try:
            return _train(*bound.args, **bound.kwargs)
        except BaseException as err:
            if not existed and not last.is_file() and out_dir.is_dir():
                shutil.rmtree(out_dir)  # everything in it was written by this call
            if isinstance(err, KeyboardInterrupt):
                if last.is_file():
                    raise Interrupted(
                        f"training stopped; {last} (step {_checkpoint_step(last)}) is kept; continue with "
                        f"`fusiondrive train {a['name']} --data {a['data_dir']} --out {out_dir} --resume`"
                    ) from None
                raise Interrupted("training stopped before its first checkpoint; nothing was kept") from None
            raise


def _checkpoint_step(path: Path) -> Any:
    try:
        return int(runs.load_checkpoint(path)["step"])
    except Exception:  # only for the message
        return "?"


def _train(
    name: str,
    data_dir: str | Path | Any,
    out_dir: str | Path,
    preset: str = "quick",
    steps: int | None = None,
    seed: int = 0,
    device: str = "auto",
    resume: bool = False,
    overrides: dict[str, Any] | None = None,
    *,
    log_every: int = 50,
    checkpoint_every: int = 1000,
    num_workers: int = 0,
    val_fraction: float = 0.0,
    val_every: int = 1000,
    progress: bool = True,
    threads: int | None = None,
    stop_at: int | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Train algorithm ``name`` on the dataset at ``data_dir`` into run directory ``out_dir``.

    ``data_dir`` may also be an opened dataset. Returns the run directory. With ``resume`` the
    run continues from ``checkpoints/last.pt`` with the config recorded in ``run.json``
    (``steps`` may raise the total) and ends on the same weights as an uninterrupted run.
    ``stop_at`` ends this call after that many updates with ``last.pt`` written, leaving
    ``config.steps`` (and so any lr schedule over the run) as it is; ``final.pt`` is written
    only when the run reaches ``config.steps``. ``on_progress(done, total)`` is called with the
    run's updates done of ``config.steps``, once before the first update and after each one.
    """
    out_dir = Path(out_dir)
    if threads is not None:
        if threads < 1:
            raise UserError(f"--threads must be >= 1, got {threads}")
        torch.set_num_threads(threads)
    entry = get_algorithm(name)
    torch_device = runs.resolve_device(device)
    _prepare_run_dir(out_dir, resume)
    dataset = open_dataset(data_dir)
    verify_dataset(dataset)  # finite values and shard checksums, before anything is written

    if resume:
        info = runs.read_run_info(out_dir)
        if info.algo != entry.name:
            raise UserError(f"{out_dir} is a {info.algo!r} run, not {entry.name!r}; resume with that name")
        if info.dataset_fingerprint != dataset.fingerprint:
            raise UserError(
                f"{out_dir} was trained on dataset {info.dataset_fingerprint}, not {dataset.fingerprint}"
            )
        if overrides:
            raise UserError(
                "--set cannot change the config of a run being resumed; start a new --out instead"
            )
        config = config_from_dict(entry.cls.config_cls, info.config)
        if steps is not None:
            config = build_config(entry, overrides=config_to_dict(config), steps=steps)
        seed, preset, spec = info.seed, info.preset, info.data_spec
        val_eps = np.asarray(info.validation_episodes, dtype=np.int64)
        record = json.loads((out_dir / RUN_FILE).read_text())
        record["config"] = config_to_dict(config)
    else:
        config = build_config(entry, preset, overrides, steps)
        kappa = manifest_cost_limit(getattr(dataset, "manifest", None))
        spec = DataSpec.from_dataset(dataset, tuple(config.modalities), cost_limit=kappa)
        if val_fraction > 0:
            from fusiondrive.data import split_episodes

            # Held-out trajectories of the training data, never the evaluation's test scenarios.
            _, val_eps = split_episodes(dataset, val_fraction, seed)
        else:
            val_eps = np.zeros(0, dtype=np.int64)
        record = _run_record(entry, config, preset, seed, spec, dataset, val_eps)

    train_set, val_set = run_samplers(dataset, entry, config, val_eps)

    seed_everything(seed)
    algo = entry.cls(config, spec, torch_device)
    ckpt_dir = out_dir / CHECKPOINT_DIR
    last_path = ckpt_dir / LAST_CHECKPOINT
    start = 0
    if resume:
        payload = runs.load_checkpoint(last_path, torch_device)
        if payload.get("dataset_fingerprint") != dataset.fingerprint:
            raise UserError(f"checkpoint {last_path} belongs to another dataset; start a new --out")
        algo.load_state_dict(payload["algo_state"])
        set_rng_state(payload["rng"])
        start = int(payload["step"])
        if start > config.steps:
            raise UserError(f"the run is already at step {start} > --steps {config.steps}; raise --steps")
    end = config.steps if stop_at is None else stop_at
    if not start <= end <= config.steps:
        raise UserError(f"cannot stop at update {end}: the run is at {start} and ends at {config.steps}")

    out_dir.mkdir(parents=True, exist_ok=True)
    runs.write_json_atomic(out_dir / RUN_FILE, record)

    def checkpoint(step: int, path: Path) -> None:
        runs.save_checkpoint(
            path,
            {
                "algo": entry.name,
                "config": config_to_dict(config),
                "step": step,
                "seed": seed,
                "algo_state": algo.state_dict(),
                "rng": rng_state(),
                # Batch indices are a function of (seed, step): this is the whole sampling state.
                "sampling": {"seed": seed, "next_step": step},
                "dataset_fingerprint": dataset.fingerprint,
            },
        )

    if not resume:
        checkpoint(0, last_path)
    metrics_path = out_dir / METRICS_FILE
    _truncate_metrics(metrics_path, start)

    weights = item_weights(dataset, entry.cls, config, train_set)
    batch_sampler = StepBatchSampler(len(train_set), config.batch_size, seed, start, end, weights)
    from fusiondrive.data import Batches

    loader = DataLoader(
        Batches(train_set),  # each batch built at once by array indexing (sampler.batch)
        sampler=batch_sampler,
        batch_size=None,
        num_workers=num_workers,
        # Worker seeds come from this generator, not the global RNG, so workers never shift it.
        generator=torch.Generator().manual_seed(seed),
        pin_memory=torch_device.type == "cuda",
        multiprocessing_context="spawn" if num_workers > 0 else None,
        worker_init_fn=ignore_sigint if num_workers > 0 else None,
    )
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    writer = SummaryWriter(str(out_dir / TB_DIR), purge_step=start + 1 if resume else None)
    batch_type = train_set.batch_type
    per_update = timesteps_per_update(entry.cls, config)
    sums: dict[str, float] = {}
    count, window_start = 0, time.perf_counter()
    bar = tqdm(total=config.steps, initial=start, disable=not progress, unit="step", desc=entry.name)
    if on_progress is not None:
        on_progress(start, config.steps)
    stop = StopRequest()  # Ctrl-C / SIGTERM: finish this update, keep it in last.pt, then stop
    try:
        with stop, metrics_path.open("a") as log:
            for step, raw in enumerate(loader, start=start):
                metrics = algo.update(batch_type.from_sampler(raw).to(torch_device), step)
                _check_finite(metrics, step, out_dir)
                for key, value in metrics.items():
                    sums[key] = sums.get(key, 0.0) + float(value)
                count += 1
                done = step + 1
                if done % log_every == 0 or done == end:
                    elapsed = time.perf_counter() - window_start
                    row = {k: v / count for k, v in sums.items()}
                    row["updates_per_s"] = count / elapsed
                    row["timesteps_per_s"] = count * per_update / elapsed
                    if val_set is not None and (done % val_every == 0 or done == end):
                        row.update(_validate(algo, val_set, config.batch_size, seed, torch_device))
                    log.write(json.dumps({"step": done, **row}) + "\n")
                    log.flush()
                    for key, value in row.items():
                        writer.add_scalar(key, value, done)
                    bar.set_postfix({k: f"{v:.3g}" for k, v in list(row.items())[:3]})
                    sums, count, window_start = {}, 0, time.perf_counter()
                if done % checkpoint_every == 0 and done != end:
                    checkpoint(done, last_path)
                bar.update(1)
                if on_progress is not None:
                    on_progress(done, config.steps)
                if stop.requested and done != end:
                    checkpoint(done, last_path)  # between two updates the state is whole
                    raise KeyboardInterrupt  # train() says which step is kept
            if end == config.steps:
                # On the finished weights (FUSION's hazard head); it starts afresh each time, so
                # resuming a finished run gives the same result.
                finished = algo.after_training(train_set, val_set, seed)
                if finished:
                    log.write(json.dumps({"step": end, **finished}) + "\n")
                    log.flush()
                    for key, value in finished.items():
                        writer.add_scalar(key, value, end)
        checkpoint(end, last_path)
        if end == config.steps:
            checkpoint(end, ckpt_dir / FINAL_CHECKPOINT)
    finally:
        bar.close()
        writer.close()
    return out_dir


@torch.no_grad()
def _validate(
    algo: Algorithm, val_set: Any, batch_size: int, seed: int, device: torch.device
) -> dict[str, float]:
    """Mean held-out loss on fixed batches of the validation trajectories (never test scenarios).

    It runs on its own random stream, seeded the same each time: building the loader's iterator
    and some losses (FUSION's bisimulation pairs) draw from torch's generator, and a draw from
    the training stream would make a run that validates at a stop (``stop_at``, the end of a
    study's curve segment) train on differently from the same run uninterrupted."""
    if type(algo).validation_losses is Algorithm.validation_losses:
        return {}  # the base's no-op: nothing to compute
    from fusiondrive.data import Batches

    sampler = StepBatchSampler(len(val_set), batch_size, seed + 1, 0, VALIDATION_BATCHES)
    sums: dict[str, float] = {}
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(seed + 1)
        # A DataLoader (not a plain loop) because its iterator draws from the generator, and the
        # validation losses of earlier runs were computed after that draw.
        for raw in DataLoader(Batches(val_set), sampler=sampler, batch_size=None):
            batch = val_set.batch_type.from_sampler(raw).to(device)
            for key, value in algo.validation_losses(batch).items():
                sums[f"val/{key}"] = sums.get(f"val/{key}", 0.0) + value / VALIDATION_BATCHES
    return sums
