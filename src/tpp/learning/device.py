"""The torch device the learned models run on, from a device setting ("cpu", "cuda", "cuda:N":
`PredictorConfig.device`, `TrainConfig.device`, the commands' `--device`)."""

from __future__ import annotations

import torch

from tpp.config import check_device_name


def resolve_device(name: str) -> torch.device:
    """The torch device `name` names. Raises ValueError for a name that is not a device setting
    or a CUDA device this torch cannot see (none at all, or fewer than `cuda:N` asks for)."""
    check_device_name(name, "--device")
    device = torch.device(name)
    if device.type == "cpu":
        return device
    if not torch.cuda.is_available():
        raise ValueError(
            f"--device {name}: this torch ({torch.__version__}) sees no CUDA device; "
            "use --device cpu"
        )
    count = torch.cuda.device_count()
    if device.index is not None and device.index >= count:
        raise ValueError(
            f"--device {name}: this torch sees {count} CUDA device(s), cuda:0 to cuda:{count - 1}"
        )
    return device
