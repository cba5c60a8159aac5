"""``dataset merge A B ... --out C``: one dataset from several, e.g. IDM and human driving.

Every episode keeps its source, driver, road and seeds; episodes are renumbered 0..N-1 in input
order (the manifest's ``collection.merged_from`` says which index range came from which input,
with its fingerprint). The inputs must agree on their observations and their env config, except
for the roads they cover (the merged dataset covers them all). Where they disagree the merge is
refused unless it is told what to keep: ``modalities`` (the observations every input has) and
``env_config_from`` (which input's env config the merged dataset records). The same inputs and
choices give byte-identical shards, so the same fingerprint.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

from fusiondrive import locks
from fusiondrive.data import schema
from fusiondrive.data.info import validate_dataset
from fusiondrive.data.storage import file_sha256, read_manifest, read_shard, write_manifest, write_shard
from fusiondrive.errors import UserError
from fusiondrive.fsio import write_errors

# Env-config keys that describe what a dataset covers rather than how its episodes were driven.
COVERAGE_KEYS = ("roads", "modalities")


def _observations(manifest: dict[str, Any], modalities: list[str]) -> str:
    return ", ".join(f"{m} {tuple(manifest['obs_shapes'][m])}" for m in modalities)


def _choose_modalities(
    inputs: list[Path], manifests: list[dict[str, Any]], keep: list[str] | None
) -> list[str]:
    first = manifests[0]
    if keep is None:
        for path, manifest in zip(inputs[1:], manifests[1:], strict=True):
            if manifest["modalities"] != first["modalities"] or manifest["obs_shapes"] != first["obs_shapes"]:
                common = [
                    m for m in first["modalities"] if all(m in other["modalities"] for other in manifests)
                ]
                raise UserError(
                    f"{inputs[0]} has observations {_observations(first, first['modalities'])}, {path} has "
                    f"{_observations(manifest, manifest['modalities'])}; give --modalities "
                    f"{','.join(common) or '...'} to keep the ones every input has"
                )
        return list(first["modalities"])
    if not keep:
        raise UserError("--modalities is empty; name the observations to keep, e.g. --modalities state,lidar")
    for path, manifest in zip(inputs, manifests, strict=True):
        missing = [m for m in keep if m not in manifest["modalities"]]
        if missing:
            raise UserError(
                f"{path} has no {', '.join(missing)} observations "
                f"(it has {', '.join(manifest['modalities'])}); keep only modalities every input has"
            )
        for m in keep:
            if manifest["obs_shapes"][m] != first["obs_shapes"][m]:
                raise UserError(
                    f"{path} has {m} observations of shape {tuple(manifest['obs_shapes'][m])}, "
                    f"{inputs[0]} of {tuple(first['obs_shapes'][m])}; observations in another layout are "
                    "refused, not reshaped"
                )
    return [m for m in schema.OBS_DTYPES if m in keep]


def _choose_env_config(
    inputs: list[Path], manifests: list[dict[str, Any]], env_config_from: Path | None, modalities: list[str]
) -> dict[str, Any]:
    configs = [m["env_config"] for m in manifests]
    if env_config_from is None:
        chosen = configs[0]
        for path, config in zip(inputs[1:], configs[1:], strict=True):
            for key in sorted(set(chosen) | set(config)):
                if key not in COVERAGE_KEYS and chosen.get(key) != config.get(key):
                    raise UserError(
                        f"the inputs were driven in different env configs: {key} is {chosen.get(key)!r} in "
                        f"{inputs[0]} and {config.get(key)!r} in {path}; give --env-config-from INPUT to say "
                        "whose env config the merged dataset records"
                    )
    else:
        matches = [
            i for i, path in enumerate(inputs) if Path(path).resolve() == Path(env_config_from).resolve()
        ]
        if not matches:
            raise UserError(f"--env-config-from {env_config_from} is not one of the inputs; name one of them")
        chosen = configs[matches[0]]
    roads = list(dict.fromkeys(road for config in configs for road in config["roads"]))
    return {**chosen, "roads": roads, "modalities": modalities}


def merge_datasets(
    inputs: list[Path],
    out: Path,
    *,
    modalities: list[str] | None = None,
    env_config_from: Path | None = None,
    created_by: str = "fusiondrive dataset merge",
) -> dict[str, Any]:
    """Merge ``inputs`` (dataset directories) into the new dataset ``out``; returns its manifest."""
    inputs = [Path(p) for p in inputs]
    out = Path(out)
    if len(inputs) < 2:
        raise UserError("dataset merge needs at least two input datasets")
    resolved = [p.resolve() for p in inputs]
    if len(set(resolved)) != len(resolved):
        raise UserError("an input dataset is named twice; name each once")
    if out.exists():
        raise UserError(f"--out {out} already exists; remove it or choose another path")
    if not out.parent.is_dir():
        raise UserError(f"the directory of --out {out} does not exist; create it first")
    manifests = [read_manifest(p) for p in inputs]
    kept = _choose_modalities(inputs, manifests, modalities)
    env_config = _choose_env_config(inputs, manifests, env_config_from, kept)
    choice = {"inputs": [m["fingerprint"] for m in manifests], "modalities": kept, "env_config": env_config}
    dataset_id = hashlib.sha256(json.dumps(choice, sort_keys=True).encode()).hexdigest()[:16]
    staging = out.parent / f".{out.name}.partial"
    with locks.hold(out, "dataset merge"), write_errors(out):
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        try:
            merged_from, files = [], []
            next_index = 0
            for number, (path, manifest) in enumerate(zip(inputs, manifests, strict=True)):
                first_index = next_index
                for entry in manifest["shards"]:
                    shard = path / entry["file"]
                    if not shard.is_file() or file_sha256(shard) != entry.get("sha256"):
                        raise UserError(
                            f"shard {entry['file']} of {path} is missing or does not match its checksum; "
                            f"check it with: fusiondrive dataset info {path}"
                        )
                    episodes = read_shard(shard, tuple(kept))
                    indices = list(range(next_index, next_index + len(episodes)))
                    for episode, index in zip(episodes, indices, strict=True):
                        episode.info["index"] = index
                    next_index += len(episodes)
                    target = staging / schema.SHARD_PATTERN.format(len(files))
                    metadata = {
                        "unit": len(files),
                        "dataset_id": dataset_id,
                        "episode_indices": indices,
                        "merged_from": {"input": number, "shard": entry["file"]},
                    }
                    write_shard(target, episodes, metadata)
                    files.append(target)
                merged_from.append(
                    {
                        "path": str(path),
                        "fingerprint": manifest["fingerprint"],
                        "dataset_id": manifest.get("dataset_id"),
                        "first_index": first_index,
                        "episodes": next_index - first_index,
                        "created_by": manifest.get("created_by"),
                        "collection": manifest.get("collection"),
                    }
                )
            collection = {
                "merged_from": merged_from,
                "modalities": kept,
                "env_config_from": str(env_config_from) if env_config_from is not None else None,
            }
            manifest = write_manifest(
                staging,
                dataset_id=dataset_id,
                env_config=env_config,
                collection=collection,
                created_by=created_by,
                shard_files=files,
            )
            problems = validate_dataset(staging)
            if problems:  # the inputs passed their checksums, so this is a bug, not bad input
                raise RuntimeError(f"the merged dataset does not validate: {problems[0]}")
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        os.replace(staging, out)  # the dataset appears whole or not at all
    return manifest
