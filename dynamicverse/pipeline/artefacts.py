"""The stage contract: the names of the artefacts stages exchange (a leaf module).

Stage modules, the runner and the cache import these names from here, never from the stage
graph, so importing one stage loads neither the others nor the pipeline runner.
"""

from __future__ import annotations

#: Input name of the source scene (its facts and per-frame loaders).
SOURCE = "source"
#: Output of the last stage: the :class:`~dynamicverse.schemas.Scene` to write.
SCENE = "scene"
#: An artefact a stage returns (a non-empty list of reasons) to leave the scene out of the
#: dataset: the runner stops the scene there and records it in ``excluded.parquet``.
EXCLUDED = "excluded"
