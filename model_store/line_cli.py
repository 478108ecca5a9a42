"""`koopline line ...`: draft a stage schema from recorded data, and check a schema + data.

::

    koopline line init --data line.csv --quality-pattern '_(thickness|width)$'
    # edit schema.json: units, controllable inputs (bounds, max_delta), quality targets
    koopline line check schema.json --data line.csv

Torch-free; the logic lives in :mod:`koopline.model_store.drafting`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["register"]


def _cmd_init(args) -> int:
    from koopline.model_store.dataset import find_data_file, read_table
    from koopline.model_store.drafting import draft_schema, read_stage_map

    table = find_data_file(args.data)
    out = args.out or table.parent / "schema.json"
    if out.exists() and not args.force:
        raise ValueError(f"{out} already exists: pass --force to overwrite it, or --out another file")
    schema, notes = draft_schema(
        read_table(table), line=args.line or table.stem, stage_pattern=args.stage_pattern,
        stage_map=read_stage_map(args.stage_map) if args.stage_map else None,
        quality_pattern=args.quality_pattern,
        qualities=[q.strip() for q in args.qualities.split(",") if q.strip()] if args.qualities else None,
        id_column=args.id_column, group_column=args.group_column, margin=args.margin)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = json.loads(schema.to_json())
    for st in doc["stages"]:
        for q in st["qualities"]:  # no target until the engineer names one (weight 0 meanwhile)
            q.pop("target")
    out.write_text(json.dumps(doc, indent=2) + "\n")
    for st in schema.stages:
        print(f"stage {st.name}: inputs {st.input_names}; qualities {st.quality_names}")
    for note in notes:
        print(f"note: {note}")
    print(f"wrote {out}. Next: fill in every unit, mark the inputs the controller may move "
          "(controllable, bounds, max_delta), give the qualities to control a weight > 0 and "
          "a target (docs/schema.md), then: koopline line check "
          f"{out} --data {args.data}")
    return 0


def _cmd_check(args) -> int:
    from koopline.model_store.drafting import check_line

    schema, problems = check_line(args.schema, args.data)
    for p in problems:
        print(p)
    errors = sum(p.severity == "error" for p in problems)
    warnings = len(problems) - errors
    if schema is not None and not errors:
        n_ctrl = sum(len(st.controllable) for st in schema.stages)
        print(f"{args.schema}: OK, line {schema.line!r}: {schema.n_stages} stages, "
              f"{len(schema.input_names)} inputs ({n_ctrl} controllable), "
              f"{len(schema.quality_names)} qualities"
              + (f"; data {args.data} OK" if args.data else "")
              + (f" ({warnings} warning(s))" if warnings else ""))
        return 0
    print(f"{args.schema}: {errors} error(s), {warnings} warning(s)")
    return 1


def register(sub: argparse._SubParsersAction) -> None:
    """Add `koopline line ...` to the top-level parser."""
    from koopline.model_store.drafting import DEFAULT_STAGE_PATTERN

    p = sub.add_parser("line", help="describe your own line: draft and check a stage schema")
    lsub = p.add_subparsers(dest="line_command", metavar="ACTION", required=True)

    q = lsub.add_parser(
        "init", help="draft a stage schema from a recorded CSV/Parquet table",
        description="Group the columns into stages (by --stage-pattern or --stage-map), take "
        "physical ranges from the data with a margin; units, controllability and quality "
        "targets are left for you to fill in (qualities start with weight 0: not controlled).")
    q.add_argument("--data", required=True, type=Path, help=".csv/.parquet file or dataset directory")
    q.add_argument("--out", type=Path, help="schema file to write (default: schema.json beside the data)")
    q.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    q.add_argument("--line", help="line name (default: the data file's name)")
    q.add_argument("--stage-pattern", default=DEFAULT_STAGE_PATTERN,
                   help="regular expression whose group 'stage' (or first group) names a "
                   "column's stage (default: the text before the first '_'); stages in the "
                   "order of their first column")
    q.add_argument("--stage-map", type=Path,
                   help='JSON file {"<stage>": {"inputs": [...], "qualities": [...]}, ...} in '
                   "line order (instead of the pattern)")
    q.add_argument("--quality-pattern", help="regular expression matching the quality columns")
    q.add_argument("--qualities", help="comma-separated quality columns")
    q.add_argument("--id-column", help="product id column (default: product_id if present)")
    q.add_argument("--group-column", help="trial/run column (default: trial if present)")
    q.add_argument("--margin", type=float, default=0.1,
                   help="physical range = data range widened by this fraction each side (default 0.1)")
    q.set_defaults(func=_cmd_init)

    q = lsub.add_parser("check", help="validate a stage schema (and its data): every problem "
                        "named with its field, column or rows; exit status 1 on errors")
    q.add_argument("schema", type=Path, help="stage schema JSON")
    q.add_argument("--data", type=Path, help=".csv/.parquet file or dataset directory to check against it")
    q.set_defaults(func=_cmd_check)
