"""Human-in-the-loop review of captions and object masks (paper section 3.5): the workflow.

The review items, the decisions, ``review.parquet`` and how readers serve a reviewed dataset
are :mod:`dynamicverse.io.review`. This module is what a person runs:

- :func:`export_queue` writes a queue folder: ``items.csv`` (one row per item, with the
  text to check and a preview image), ``previews/<item>.jpg`` and an empty ``decisions.csv``.
- :func:`apply_decisions` reads a filled-in ``decisions.csv`` (``item, decision, text,
  reviewer``; decision ``accept``, ``edit`` (captions only, ``text`` holds the new caption) or
  ``reject``) and commits them as the dataset's next version: a review part
  ``_catalog/review-<version>.parquet`` (:func:`~dynamicverse.io.review.review_schema`) that
  the snapshot lists with its sha256 (:mod:`dynamicverse.io.snapshot`). The scenes, frames
  and shards are never changed.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import datetime, timezone

from dynamicverse.errors import CatalogError, DatasetExistsError, SchemaError
from dynamicverse.io import fs, layout
from dynamicverse.io import snapshot as snapshots
from dynamicverse.io.atomic import write_bytes_atomic, write_parquet_atomic
from dynamicverse.io.tarshard import sha256_of
from dynamicverse.io.review import (
    DECISIONS,
    OBJECT_MASK,
    Decision,
    ItemRef,
    Review,
    item_source,
    item_text,
    parse_item_id,
    read_review,
    scene_items,
)
from dynamicverse.schemas import SceneInfo

#: Columns of ``items.csv`` and ``decisions.csv`` in a queue folder.
ITEMS_COLUMNS = ("item", "scene", "kind", "object_id", "category", "text", "preview", "review_decision", "review_text")
DECISIONS_COLUMNS = ("item", "decision", "text", "reviewer")
#: Frames shown in an object's preview strip and a scene's contact sheet.
PREVIEW_FRAMES = 4
PREVIEW_JPEG_QUALITY = 90


# -- applying decisions ---------------------------------------------------------------------


@dataclass
class ApplyReport:
    """What :func:`apply_decisions` did."""

    review_path: str
    """The ``review.parquet`` written."""
    decisions: int = 0
    """Decisions read from the CSV."""
    counts: dict[str, int] = field(default_factory=dict)
    """Decisions of this CSV by kind of decision."""
    skipped: int = 0
    """CSV rows with an item but no decision yet (left for later)."""
    items: int = 0
    """Items with a decision in the review table after applying (earlier applies included)."""


def apply_decisions(path: str | os.PathLike, decisions_csv: str | os.PathLike, *, reviewer: str | None = None,
                    now: datetime | None = None) -> ApplyReport:
    """Apply a decisions CSV to the dataset at ``path`` (a local directory).

    The decisions are merged into the active review (a later decision on an item replaces an
    earlier one), ``review.parquet`` is written atomically and then ``manifest.json`` with the
    new sha256 under ``catalog``. Nothing is applied if any row is bad.

    Args:
        path: dataset directory.
        decisions_csv: CSV with columns ``item, decision[, text][, reviewer]`` (extra columns are
            ignored; rows without a decision are skipped).
        reviewer: reviewer name for rows whose ``reviewer`` cell is empty.
        now: the time recorded for these decisions (default: the current UTC time).

    Raises:
        SchemaError: a bad row: unknown item, bad decision, an edit without text (the message
            names the CSV file, line and field).
    """
    from dynamicverse.io.reader import open_dataset

    root = os.fspath(path)
    if fs.is_url(root):
        raise CatalogError("decisions can only be applied to a local dataset directory", file=root)
    with snapshots.DatasetLock(root, "review apply"):
        dataset = open_dataset(root, review=False)
        stamp = (now or datetime.now(timezone.utc)).astimezone(timezone.utc).isoformat(timespec="seconds")
        decisions, skipped = read_decisions(decisions_csv, dataset, reviewer=reviewer, time=stamp)
        review = (read_review(dataset) or Review()).merged(decisions)

        def with_review(snapshot: dict, version: int) -> dict:
            name = layout.review_part_name(version)
            write_parquet_atomic(review.table(), os.path.join(root, name))
            snapshot["catalog"]["review"] = {"name": name, "sha256": sha256_of(os.path.join(root, name))}
            return snapshot

        committed = snapshots.commit_change(root, "review apply", with_review)
    counts: dict[str, int] = {}
    for d in decisions:
        counts[d.decision] = counts.get(d.decision, 0) + 1
    return ApplyReport(os.path.join(root, committed["catalog"]["review"]["name"]), len(decisions), counts, skipped, len(review))


def read_decisions(csv_path: str | os.PathLike, dataset, *, reviewer: str | None, time: str) -> tuple[list[Decision], int]:
    """The decisions of a decisions CSV, checked against ``dataset``'s catalog, and the number of undecided rows.

    Raises:
        SchemaError: naming the CSV file, line and field of the first bad row.
    """
    csv_path = os.fspath(csv_path)
    name = os.path.basename(csv_path)
    try:
        with open(csv_path, encoding="utf-8-sig", newline="") as f:
            rows = list(_numbered_rows(csv.reader(f)))
    except csv.Error as err:
        raise SchemaError(f"not a readable CSV file: {err}", file=csv_path) from None
    if not rows:
        raise SchemaError(f"empty file; expected a header {','.join(DECISIONS_COLUMNS)}", file=csv_path)
    header = [cell.strip().lower() for cell in rows[0][1]]
    for column in ("item", "decision"):
        if column not in header:
            raise SchemaError(f"line 1: the header has no {column!r} column (expected {','.join(DECISIONS_COLUMNS)})",
                              file=csv_path, field=column)
    decisions: list[Decision] = []
    first_line: dict[str, int] = {}
    skipped = 0
    for line, cells in rows[1:]:
        values = {column: (cells[i].strip() if i < len(cells) else "") for i, column in enumerate(header)}
        if not any(values.values()):
            continue
        if not values["decision"] and values["item"]:
            skipped += 1
            continue
        try:
            decision = _decision_of_row(values, dataset, reviewer, time, f"{name}:{line}")
        except _RowError as err:
            raise SchemaError(f"line {line}: {err.message}", file=csv_path, field=err.field) from None
        item = decision.ref.id
        if item in first_line:
            raise SchemaError(f"line {line}: item {item!r} was already decided on line {first_line[item]}", file=csv_path, field="item")
        first_line[item] = line
        decisions.append(decision)
    return decisions, skipped


def _numbered_rows(reader) -> Iterable[tuple[int, list[str]]]:
    """``(first line number, cells)`` of each CSV record (quoted cells may span lines)."""
    line = 1
    for cells in reader:
        yield line, cells
        line = reader.line_num + 1


class _RowError(Exception):
    def __init__(self, message: str, field: str) -> None:
        super().__init__(message)
        self.message, self.field = message, field


def _decision_of_row(values: dict, dataset, default_reviewer: str | None, time: str, origin: str) -> Decision:
    try:
        ref = parse_item_id(values["item"])
    except ValueError as err:
        raise _RowError(str(err), "item") from None
    try:
        info = dataset.scene_info(ref.scene)
    except KeyError:
        raise _RowError(f"unknown item {ref.id!r}: the dataset has no scene {ref.scene!r}", "item") from None
    try:
        original = item_text(info, ref)
    except ValueError as err:
        raise _RowError(f"unknown item {ref.id!r}: {err}", "item") from None
    decision = values["decision"].lower()
    if decision not in DECISIONS:
        raise _RowError(f"expected a decision of {', '.join(DECISIONS)}, got {values['decision']!r}", "decision")
    text = values.get("text", "")
    if decision == "edit" and not ref.is_caption:
        raise _RowError(f"item {ref.id!r} is a mask: masks can be accepted or rejected, not edited", "decision")
    if decision == "edit" and not text:
        raise _RowError(f"item {ref.id!r}: an edit needs the new caption in the 'text' column", "text")
    if decision != "edit" and text:
        raise _RowError(f"item {ref.id!r}: 'text' is only for edits, this row says {decision!r}", "text")
    who = values.get("reviewer", "") or default_reviewer
    if not who:
        raise _RowError(f"item {ref.id!r}: no reviewer (fill the 'reviewer' column or pass --reviewer)", "reviewer")
    return Decision(ref, decision, original, text if decision == "edit" else None, who, time, item_source(info, ref), origin)


# -- exporting a queue ----------------------------------------------------------------------


@dataclass
class QueueReport:
    """What :func:`export_queue` wrote."""

    out_dir: str
    scenes: int = 0
    captions: int = 0
    """Caption items (scene-level and object captions)."""
    masks: int = 0
    """Object-mask items."""

    @property
    def items(self) -> int:
        return self.captions + self.masks

    @property
    def items_path(self) -> str:
        return os.path.join(self.out_dir, "items.csv")

    @property
    def decisions_path(self) -> str:
        return os.path.join(self.out_dir, "decisions.csv")


def preview_path(ref: ItemRef) -> str:
    """The preview image of an item, relative to the queue folder: ``previews/<item id>.jpg``."""
    return f"previews/{ref.id}.jpg"


def export_queue(path: str | os.PathLike, out_dir: str | os.PathLike) -> QueueReport:
    """Write the review queue of the dataset at ``path`` into ``out_dir`` (created; must be empty).

    ``items.csv`` has one row per item (:data:`ITEMS_COLUMNS`): its id, scene, kind, object id
    and category, the catalog text to check (empty for masks), the preview image, and the
    item's decision and edited text in the active review, if any. Previews: a contact sheet
    of the scene (:func:`~dynamicverse.viz.contact_sheet`) for scene-level captions; a strip of
    frames with only that object's mask overlaid (:func:`~dynamicverse.viz.object_strip`) for
    object captions and masks. Images show
    the catalog as stored (a rejected object's mask is still drawn). ``decisions.csv`` holds
    the header ``item,decision,text,reviewer``.

    Raises:
        DatasetExistsError: ``out_dir`` exists and is not empty.
    """
    from dynamicverse.io.reader import open_dataset

    out = os.fspath(out_dir)
    if os.path.isdir(out) and os.listdir(out):
        raise DatasetExistsError("the queue folder is not empty; choose a new one", file=out)
    dataset = open_dataset(path, review=False)
    review = read_review(dataset) or Review()
    report = QueueReport(out)
    rows = []
    for scene_id in dataset.scene_ids:
        handle = dataset.scene(scene_id)
        items = scene_items(handle.info)
        _write_previews(handle, items, out)
        rows.extend(_item_row(handle.info, ref, review.decisions.get(ref.id)) for ref in items)
        report.scenes += 1
        report.masks += sum(ref.kind == OBJECT_MASK for ref in items)
        report.captions += sum(ref.is_caption for ref in items)
    write_bytes_atomic(report.items_path, _csv_bytes(ITEMS_COLUMNS, rows))
    write_bytes_atomic(report.decisions_path, _csv_bytes(DECISIONS_COLUMNS, []))
    return report


def _item_row(info: SceneInfo, ref: ItemRef, decision: Decision | None) -> list:
    obj = next((o for o in info.objects if o.id == ref.object_id), None)
    return [
        ref.id, ref.scene, ref.kind, "" if obj is None else obj.id, "" if obj is None else obj.category,
        item_text(info, ref) or "", preview_path(ref),
        "" if decision is None else decision.decision, "" if decision is None or decision.new is None else decision.new,
    ]


def _csv_bytes(header: Iterable[str], rows: Iterable[list]) -> bytes:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return buffer.getvalue().encode("utf-8")


def _write_previews(handle, items: list[ItemRef], out: str) -> None:
    """Write each item's preview JPEG; items showing the same picture share one encoding."""
    from dynamicverse.io.codecs import encode_rgb_jpg
    from dynamicverse.viz import contact_sheet, object_strip

    encoded: dict[object, bytes] = {}
    for ref in items:
        key = ref.object_id  # None: the scene's sheet; an id: that object's strip
        if key not in encoded:
            image = contact_sheet(handle, PREVIEW_FRAMES) if key is None else object_strip(handle, key, PREVIEW_FRAMES)
            encoded[key] = encode_rgb_jpg(image, PREVIEW_JPEG_QUALITY)
        write_bytes_atomic(os.path.join(out, *preview_path(ref).split("/")), encoded[key])
