"""Does the discrete CVAE's posterior use the future? Short runs of one objective each on the
cached windows, then on validation windows: the KL of the posterior to the prior, the mutual
information between stage-1 mode and future (H(mean q1) - mean H(q1)), how often the
posterior's (and the prior's) most likely leaf is the winner-takes-all leaf, the best leaf's
displacement and the spread of the leaves' displacements (0: the modes collapsed into one).
`results/cvae/probe.json` has the figures of the shipped posterior;
`results/cvae/probe_start_features.json` those of a first posterior that read only the future's
poses relative to the start (no offsets from constant velocity).

    taskset -c 1 python benchmarks/cvae_probe.py --data ../shared/data --steps 300 \
        --out results/cvae/probe.json
    taskset -c 1 python benchmarks/cvae_probe.py --data ../shared/data \
        --checkpoint src/tpp/models/raster.pt --out results/cvae/checkpoints.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from tpp.io import DEFAULT_DATA_DIR, write_json
from tpp.learning.config import ModelConfig, TrainConfig, WindowConfig
from tpp.learning.dataset import split_windows
from tpp.learning.learned import load_model
from tpp.learning.training import WindowBatch, forward_tree, train, tree_losses

OBJECTIVES = {  # name -> (wta_weight, kl_weight, posterior_winner_weight)
    "elbo": (0.0, 1.0, 0.0),
    "elbo+wta": (1.0, 1.0, 0.0),
    "elbo+wta, kl 0.05": (1.0, 0.05, 0.0),
    "elbo+wta+posterior wta": (1.0, 1.0, 0.5),
}


def diagnostics(model, windows, config: TrainConfig) -> dict[str, float]:
    model.eval()
    with torch.no_grad():
        batch = WindowBatch.from_windows(windows)
        output = forward_tree(model, batch)
        terms = tree_losses(output, batch, config)
        states = output.states[..., :2]
        target = (batch.agent_valid & (batch.agent_kind == 0)).unsqueeze(-1) & batch.future_valid
        mask = target.float()
        disp = (states - batch.agent_future[..., :2].unsqueeze(1)).norm(dim=-1)
        per_leaf = (disp * mask.unsqueeze(1)).sum((2, 3)) / mask.sum((1, 2)).clamp(min=1)[:, None]
        has = mask.sum((1, 2)) > 0
        p_leaf = (output.log_prob1.unsqueeze(-1) + output.log_prob2).exp().flatten(1)[has]
        per_leaf = per_leaf[has]
        winner = per_leaf.argmin(1)
        figures = {
            "prior_picks_winner": float((p_leaf.argmax(1) == winner).float().mean()),
            "best_leaf_ade": float(per_leaf.min(1).values.mean()),
            "prior_expected_ade": float((p_leaf * per_leaf).sum(1).mean()),
            "leaf_spread": float((per_leaf.max(1).values - per_leaf.min(1).values).mean()),
        }
        if output.log_post1 is not None:  # a CVAE model
            q1 = output.log_post1.exp()[has]
            q_leaf = (output.log_post1.unsqueeze(-1) + output.log_post2).exp().flatten(1)[has]
            mean_q1 = q1.mean(0)
            entropy = -(q1 * q1.clamp(min=1e-12).log()).sum(-1).mean()
            mutual = -(mean_q1 * mean_q1.clamp(min=1e-12).log()).sum() - entropy
            figures |= {
                "kl": float(terms["kl"]),
                "mutual_information_stage1": float(mutual),
                "posterior_picks_winner": float((q_leaf.argmax(1) == winner).float().mean()),
                "posterior_expected_ade": float((q_leaf * per_leaf).sum(1).mean()),
            }
    model.train()
    return figures


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", default=DEFAULT_DATA_DIR)
    parser.add_argument("--model", default="behavior")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--out", default="../runs/cvae/probe.json")
    parser.add_argument("--objectives", nargs="+", default=list(OBJECTIVES), choices=OBJECTIVES)
    parser.add_argument(
        "--checkpoint", nargs="+", default=[], help="only the figures of trained checkpoints"
    )
    args = parser.parse_args()
    train_windows, val_windows = split_windows(args.data, WindowConfig())
    pick = np.sort(np.random.default_rng(1).choice(len(val_windows), 256, replace=False))
    val_windows = val_windows.take(pick)
    if args.checkpoint:
        checkpoints = {}
        for path in args.checkpoint:
            figures = diagnostics(load_model(path), val_windows, TrainConfig())
            checkpoints[path] = figures
            print(path, {k: round(v, 3) for k, v in figures.items()}, flush=True)
        write_json(args.out, checkpoints)
        return
    model_config = ModelConfig(architecture=args.model, latent_posterior=True)
    result = {"model": args.model, "steps": args.steps, "objectives": {}}
    if Path(args.out).is_file():  # resumable: earlier objectives stay
        result = json.loads(Path(args.out).read_text())
    for name in args.objectives:
        wta, kl, winner = OBJECTIVES[name]
        config = TrainConfig(
            max_steps=args.steps,
            num_threads=1,
            val_every=10**9,
            wta_weight=wta,
            kl_weight=kl,
            posterior_winner_weight=winner,
        )
        trained = train(train_windows, None, model_config, config)
        figures = diagnostics(trained.model, val_windows, config)
        result["objectives"][name] = {"train_config": dataclasses.asdict(config), **figures}
        print(name, {k: round(v, 3) for k, v in figures.items()}, flush=True)
        write_json(args.out, result)


if __name__ == "__main__":
    main()
