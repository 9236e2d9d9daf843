"""The --device flag of every command that runs a model: checked once, before any work, so that a device torch
cannot use here is one line naming the flag (exit 2), never a traceback from inside a model."""

from __future__ import annotations

from promptdrive.common.errors import BadValue


def check_device(text: str | None, flag: str = "--device") -> None:
    """BadValue unless torch can place a tensor on `text` here (None: the command picks one, always fine)."""
    if text is None:
        return
    import torch

    try:
        device = torch.device(text)
    except (RuntimeError, ValueError):
        raise BadValue(f"{flag} {text!r}: not a torch device; expected cpu, cuda or cuda:N") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise BadValue(f"{flag} {text}: torch sees no CUDA device here (torch.cuda.is_available() is False); "
                           "use --device cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise BadValue(f"{flag} {text}: there are {torch.cuda.device_count()} CUDA devices here (0 to "
                           f"{torch.cuda.device_count() - 1})")
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise BadValue(f"{flag} {text}: torch has no MPS device here; use --device cpu")
    elif device.type not in ("cpu", "cuda", "mps"):
        raise BadValue(f"{flag} {text}: this project runs on cpu, cuda or mps, not {device.type}")
