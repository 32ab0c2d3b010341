"""The per-scene tables beside a dataset: scenes that failed, and scenes a stage left out.

Both are Parquet tables at the root of the output folder, one row per scene, sorted by scene
id, written atomically and removed when they would be empty (a dataset nothing went wrong
with has neither):

    failures.parquet   scene, stage, error, message, traceback, time
    excluded.parquet   scene, stage, reasons, time

``failures.parquet`` is written by :func:`~dynamicverse.io.writer.write_dataset`
(``on_error="skip"``, stage ``"write"``) and by the pipeline's build and merge;
``excluded.parquet`` by the pipeline (a stage returned the ``excluded`` artefact, e.g. the
quality filter). Datasets written by package 0.1.0 recorded :func:`write_dataset`'s failures
in ``failures.json`` instead (a list of ``scene_id, error, message, traceback``);
:func:`read_failures` reads that file when there is no Parquet table, and the next
:func:`write_failures` replaces it. Nothing else reads these tables: a dataset opens and
validates with or without them.
"""

from __future__ import annotations

import json
import os
from datetime import datetime, timezone

from dynamicverse.io import layout
from dynamicverse.io.atomic import write_parquet_atomic

#: The failures table of an output folder.
FAILURES = layout.FAILURES
#: The table of scenes a stage left out of the dataset.
EXCLUSIONS = layout.EXCLUSIONS


def failure_row(scene_id: str, stage: str, err: BaseException, trace: str) -> dict:
    """A row of the failures table: ``stage`` is where ``err`` happened, ``trace`` its traceback."""
    return {"scene": scene_id, "stage": stage, "error": type(err).__name__, "message": str(err), "traceback": trace,
            "time": datetime.now(timezone.utc)}


def exclusion_row(scene_id: str, stage: str, reasons) -> dict:
    """A row of the exclusions table: ``stage`` left the scene out for ``reasons`` (texts)."""
    return {"scene": scene_id, "stage": stage, "reasons": list(reasons), "time": datetime.now(timezone.utc)}


def read_failures(out: str | os.PathLike) -> dict[str, dict]:
    """Scene id -> row of ``out/failures.parquet`` (or of a previous release's ``failures.json``);
    empty if there is neither."""
    rows = _read(out, FAILURES)
    if rows or not os.path.exists(os.path.join(out, layout.LEGACY_FAILURES)):
        return rows
    with open(os.path.join(out, layout.LEGACY_FAILURES), encoding="utf-8") as f:
        legacy = json.load(f)
    return {row["scene_id"]: {"scene": row["scene_id"], "stage": "write", "error": row.get("error"), "message": row.get("message"),
                              "traceback": row.get("traceback"), "time": None} for row in legacy}


def write_failures(out: str | os.PathLike, failures: dict[str, dict]) -> None:
    """Write the failures table sorted by scene id (atomically), or remove it when empty; a
    previous release's ``failures.json`` is removed either way (the table replaces it)."""
    _write(out, FAILURES, failures, _failures_schema())
    legacy = os.path.join(out, layout.LEGACY_FAILURES)
    if os.path.exists(legacy):
        os.remove(legacy)


def read_exclusions(out: str | os.PathLike) -> dict[str, dict]:
    """Scene id -> row of ``out/excluded.parquet`` (empty if there is none)."""
    return _read(out, EXCLUSIONS)


def write_exclusions(out: str | os.PathLike, excluded: dict[str, dict]) -> None:
    """Write the exclusions table sorted by scene id (atomically), or remove it when empty."""
    _write(out, EXCLUSIONS, excluded, _exclusions_schema())


def _failures_schema():
    import pyarrow as pa

    return pa.schema([("scene", pa.string()), ("stage", pa.string()), ("error", pa.string()), ("message", pa.string()),
                      ("traceback", pa.string()), ("time", pa.timestamp("us", tz="UTC"))])


def _exclusions_schema():
    import pyarrow as pa

    return pa.schema([("scene", pa.string()), ("stage", pa.string()), ("reasons", pa.list_(pa.string())),
                      ("time", pa.timestamp("us", tz="UTC"))])


def _read(out, name: str) -> dict[str, dict]:
    """Scene id -> row of the per-scene table ``out/name`` (empty if there is none)."""
    import pyarrow.parquet as pq

    path = os.path.join(out, name)
    return {row["scene"]: row for row in pq.read_table(path).to_pylist()} if os.path.exists(path) else {}


def _write(out, name: str, rows: dict[str, dict], schema) -> None:
    """Write a per-scene table sorted by scene id (atomically), or remove it when empty."""
    import pyarrow as pa

    path = os.path.join(out, name)
    if not rows:
        if os.path.exists(path):
            os.remove(path)
        return
    write_parquet_atomic(pa.Table.from_pylist([rows[s] for s in sorted(rows)], schema=schema), path)
