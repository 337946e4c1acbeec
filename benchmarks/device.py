"""The learned model on one CPU core against a CUDA device, in the same run: prediction of the
standard tree (`tpp.bench.standard_inputs`: all ego nodes, 16 scenario leaves, 12 agents), a
whole TPP plan with the learned predictor, and one training step (`tpp.bench.train_step_ms`: both
stages, the losses, backward, the optimiser, on 32 windows). Medians [ms]; each CUDA figure after
warm-up calls, with `torch.cuda.synchronize()` before the timing and at the end of each call
(prediction and planning end on the CPU; the training step synchronises itself). Without a CUDA
device it prints the CPU rows and says so.

    taskset -c 0 python benchmarks/device.py [--repeats 20] [--train-repeats 10] \
        [--out ../runs/device.json]
"""

from __future__ import annotations

import argparse

import torch

from tpp.bench import learned_ms, standard_inputs, train_step_ms
from tpp.io import write_json

FIGURES = {  # key -> what it times
    "predict_learned_ms": "prediction, standard tree",
    "plan_learned_ms": "whole plan, learned",
    "train_step_ms": "training step, 32 windows",
}


def device_figures(device: str, repeats: int, train_repeats: int, batch_size: int) -> dict:
    """The medians of `FIGURES` [ms] with the model on `device`."""
    scene, config, tree, _ = standard_inputs()
    is_cuda = device.startswith("cuda")
    if is_cuda:  # the context, the kernels' first launches and the allocator, untimed
        learned_ms(scene, tree, config, 5, device)
        train_step_ms(2, batch_size, device)
        torch.cuda.synchronize()
    figures = learned_ms(scene, tree, config, 5 * repeats, device)  # it times a fifth
    if is_cuda:
        torch.cuda.synchronize()
    figures["train_step_ms"] = train_step_ms(train_repeats, batch_size, device)
    return figures


def table(results: dict) -> str:
    """Markdown: one row per figure, a column per device, and the CPU / CUDA ratio."""
    columns = ["CPU, 1 core [ms]"]
    if "cuda" in results["devices"]:
        columns += [f"{results['cuda_name']} [ms]", "CPU / GPU"]
    lines = ["| | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    for key, label in FIGURES.items():
        cpu = results["devices"]["cpu"][key]
        cells = [f"{cpu:.1f}"]
        if "cuda" in results["devices"]:
            cuda = results["devices"]["cuda"][key]
            cells += [f"{cuda:.1f}", f"{cpu / cuda:.1f}x"]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20, help="timed predictions and plans")
    parser.add_argument("--train-repeats", type=int, default=10, help="timed training steps")
    parser.add_argument("--batch-size", type=int, default=32, help="windows per training step")
    parser.add_argument("--out", help="write the JSON here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    has_cuda = torch.cuda.is_available()
    results = {
        "torch": torch.__version__,
        "cpu_threads": torch.get_num_threads(),
        "cuda_name": torch.cuda.get_device_name() if has_cuda else None,
        "batch_size": args.batch_size,
        "devices": {},
    }
    for device in ("cpu", "cuda") if has_cuda else ("cpu",):
        results["devices"][device] = device_figures(
            device, args.repeats, args.train_repeats, args.batch_size
        )
    print(table(results), end="")
    if not has_cuda:
        print(f"no CUDA device present (torch {torch.__version__}): the CPU rows only")
    if args.out:
        write_json(args.out, results)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
