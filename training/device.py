"""The torch device a command is asked to use, checked before any work starts."""

from __future__ import annotations

import torch


def check_device(name: str | None) -> None:
    """Raise ValueError (one line) for a --device that is not a torch device or not here."""
    if name is None:
        return
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"--device {name}: not a torch device; use cpu, cuda or cuda:N") from None
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        raise ValueError(
            f"--device {name}: torch sees {torch.cuda.device_count()} CUDA GPU(s) here; use "
            "--device cpu or a GPU that exists"
        )


__all__ = ["check_device"]
