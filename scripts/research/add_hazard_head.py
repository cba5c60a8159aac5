"""Give a finished FUSION run the hazard head that training with ``--set hazard_horizon=K`` ends with.

    python scripts/research/add_hazard_head.py RUN OUT --horizon K [--steps N] [--threads 1]

OUT becomes a copy of RUN whose config records ``hazard_horizon`` / ``hazard_steps`` and whose
checkpoints hold the head, fitted by the same ``FusionAlgorithm.after_training`` (same seed, same
training episodes) that ends a run trained with those settings. The head is drawn on a side
stream and theta's optimizer never holds it, so such a run ends on the weights RUN ended on
(``tests/algos/test_fusion_hazard.py`` checks this): OUT is what training with the head would
have written, without training again. RUN is only read.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import torch

from fusiondrive.algos import runs
from fusiondrive.algos.presets import config_from_dict, config_to_dict
from fusiondrive.algos.registry import get_algorithm
from fusiondrive.algos.trainer import run_samplers
from fusiondrive.spec import CHECKPOINT_DIR, FINAL_CHECKPOINT, LAST_CHECKPOINT, METRICS_FILE, RUN_FILE

HAZARD_KEY = "hazard_head."


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--horizon", type=int, required=True)
    parser.add_argument("--steps", type=int, default=None, help="hazard_steps (default: the config's)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if args.out.exists():
        sys.exit(f"{args.out} exists; pass a new directory")
    torch.set_num_threads(args.threads)
    info = runs.read_run_info(args.run)
    entry = get_algorithm(info.algo)
    settings = {**info.config, "hazard_horizon": args.horizon}
    if args.steps is not None:
        settings["hazard_steps"] = args.steps
    config = config_from_dict(entry.cls.config_cls, settings)
    dataset = runs.open_run_dataset(info)
    val_eps = np.asarray(info.validation_episodes, dtype=np.int64)
    train_set, val_set = run_samplers(dataset, entry, config, val_eps)

    algo = entry.cls(config, info.data_spec, "cpu")
    payload = runs.load_checkpoint(args.run / CHECKPOINT_DIR / FINAL_CHECKPOINT)
    states = payload["algo_state"].get("members", [payload["algo_state"]])
    for member, state in zip(algo.members, states, strict=True):
        missing, unexpected = member.model.load_state_dict(state["model"], strict=False)
        if unexpected or any(not key.startswith(HAZARD_KEY) for key in missing):
            sys.exit(f"{args.run}: not a FUSION model this version can extend ({missing + unexpected})")
        member.opt_theta.load_state_dict(state["opt_theta"])
        member.opt_phi.load_state_dict(state["opt_phi"])
    metrics = algo.after_training(train_set, val_set, info.seed)
    print(json.dumps(metrics))

    shutil.copytree(args.run, args.out)
    record = json.loads((args.out / RUN_FILE).read_text())
    record["config"] = config_to_dict(config)
    runs.write_json_atomic(args.out / RUN_FILE, record)
    with (args.out / METRICS_FILE).open("a") as log:
        log.write(json.dumps({"step": int(payload["step"]), **metrics}) + "\n")
    for name in (FINAL_CHECKPOINT, LAST_CHECKPOINT):
        runs.save_checkpoint(
            args.out / CHECKPOINT_DIR / name,
            {**payload, "config": config_to_dict(config), "algo_state": algo.state_dict()},
        )


if __name__ == "__main__":
    main()
