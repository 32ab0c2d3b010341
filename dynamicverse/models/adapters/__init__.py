"""Adapters for the learned models of the paper. Each module imports its model package only
when an adapter is built, and raises a clear :class:`ImportError` naming what to install (or
:class:`FileNotFoundError` naming the checkpoint to point at) when it is missing."""

from __future__ import annotations

import importlib
from pathlib import Path

MODELS_EXTRA = 'pip install "dynamicverse[models]"'


def require(module: str, install: str, what: str):
    """Import ``module`` or raise an ImportError saying how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(f"{what} needs the {module!r} package, which is not installed: {install}") from err


def local_checkpoint(path, what: str, hint: str) -> Path:
    """``path`` as an existing file or directory, or a FileNotFoundError saying where to point."""
    p = Path(path).expanduser()
    if not p.exists():
        raise FileNotFoundError(f"{what} checkpoint {str(p)!r} does not exist; {hint}")
    return p


def looks_like_path(name) -> bool:
    """True for local paths (``./x``, ``/x``, ``~/x``, ``x.pth``, or anything that exists) rather than hub ids."""
    s = str(name)
    return (
        isinstance(name, Path)
        or s.startswith((".", "/", "~"))
        or s.endswith((".pth", ".pt", ".ckpt", ".bin", ".safetensors"))
        or Path(s).expanduser().exists()
    )


def torch_device(device):
    import torch

    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)
