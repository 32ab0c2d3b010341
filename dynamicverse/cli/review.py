"""``dynamicverse review export|apply``: human-in-the-loop review of captions and object masks.

``export PATH -o QUEUE`` writes ``QUEUE/items.csv`` (one row per caption and object mask),
preview images and an empty ``QUEUE/decisions.csv``; ``apply PATH DECISIONS`` records the
accept / edit / reject decisions in ``PATH/review.parquet`` (see :mod:`dynamicverse.review`; what
readers then serve is :mod:`dynamicverse.io.review`).
"""

from __future__ import annotations


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("review", help="export a review queue of captions and masks; apply reviewers' decisions")
    actions = parser.add_subparsers(dest="review_command", required=True, metavar="ACTION")

    export = actions.add_parser("export", help="write items.csv, preview images and an empty decisions.csv for a dataset")
    export.add_argument("path", help="dataset directory")
    export.add_argument("-o", "--out", required=True, help="queue directory to write (created; must be empty)")
    export.set_defaults(run=run_export)

    apply = actions.add_parser("apply", help="apply a decisions.csv (accept / edit / reject) to the dataset's review table")
    apply.add_argument("path", help="dataset directory")
    apply.add_argument("decisions", help="decisions CSV: item, decision, text, reviewer")
    apply.add_argument("--reviewer", help="reviewer name for rows whose reviewer cell is empty")
    apply.set_defaults(run=run_apply)


def run_export(args) -> int:
    from dynamicverse.review import export_queue

    queue = export_queue(args.path, args.out)
    print(f"{args.out}: {queue.items} items ({queue.captions} captions, {queue.masks} masks) of {queue.scenes} scenes; "
          f"fill in {queue.decisions_path}")
    return 0


def run_apply(args) -> int:
    from dynamicverse.review import apply_decisions

    applied = apply_decisions(args.path, args.decisions, reviewer=args.reviewer)
    counts = ", ".join(f"{n} {decision}" for decision, n in sorted(applied.counts.items())) or "none"
    print(f"{applied.review_path}: {applied.decisions} decisions applied ({counts}), {applied.skipped} rows without a decision "
          f"skipped; {applied.items} items reviewed in all")
    return 0
