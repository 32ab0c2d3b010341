"""dynamicverse: physically-aware 4D data from monocular video.

``import dynamicverse`` is cheap: torch, pyarrow, OpenCV and webdataset load only
when one of the names below is first used.

Main entry points:
    - :func:`write_dataset`, :class:`ShardWriter`: scenes to WebDataset shards plus a Parquet catalog.
    - :func:`open_dataset`: a handle on a written dataset (local path or http(s) URL).
    - :mod:`dynamicverse.loaders`: PyTorch datasets over those shards.
    - :mod:`dynamicverse.synthetic`: procedural 4D scenes with full ground truth.
    - :func:`reconstruct`: cameras, metric depth and dynamic masks of a video (dynamic BA).
"""

from __future__ import annotations

from dynamicverse._lazy import lazy_getattr

__version__ = "0.1.0"

_LAZY = {
    "ShardWriter": "dynamicverse.io.writer",
    "write_dataset": "dynamicverse.io.writer",
    "open_dataset": "dynamicverse.io.reader",
    "Dataset": "dynamicverse.io.reader",
    "reconstruct": "dynamicverse.reconstruction.api",
}

__all__ = ["__version__", *_LAZY]

__getattr__ = lazy_getattr(__name__, _LAZY)
