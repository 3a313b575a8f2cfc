"""A batch's records (a campaign's, a study's, a fleet comparison's) as a table for analysis: JSON
lines as they are kept, or flat columns as CSV or Parquet (pyarrow, the optional ``arrow`` extra).

Flat columns: a nested mapping's keys joined by dots (``params.task``, ``metrics.min_separation_m``),
a list as its JSON text; the columns are every key any record has, in the order first met, a
record without one left empty (null). The column names are listed in docs/usage.md (Records).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from collections.abc import Iterable
from pathlib import Path

FORMATS = ("jsonl", "csv", "parquet")


class RecordsError(ValueError):
    """The records cannot be written as asked (a format that needs a file or a missing package)."""


def flatten(rec: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}, "c": [1, 2]}`` -> ``{"a.b": 1, "c": "[1, 2]"}``."""
    out: dict = {}
    for k, v in rec.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out |= flatten(v, name + ".")
        else:
            out[name] = json.dumps(v) if isinstance(v, list) else v
    return out


def table(records: Iterable[dict]) -> tuple[list[str], list[dict]]:
    """(columns, flat rows): every key any record has, in the order first met."""
    rows = [flatten(r) for r in records]
    columns = list(dict.fromkeys(k for r in rows for k in r))
    return columns, rows


def write(records: list[dict], fmt: str, out: Path | None = None) -> None:
    """``records`` as ``fmt`` into ``out`` (standard output if None; Parquet needs a file)."""
    if fmt not in FORMATS:
        raise RecordsError(f"--format {fmt}: one of {', '.join(FORMATS)}")
    if fmt == "parquet":
        if out is None:
            raise RecordsError("--format parquet writes a file: give --out FILE")
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            raise RecordsError("--format parquet needs pyarrow: pip install 'cmpc-sitl[arrow]'") from None
        columns, rows = table(records)
        try:
            pq.write_table(pa.table({c: _column(pa, [r.get(c) for r in rows]) for c in columns}), out)
        except OSError as e:
            raise RecordsError(f"--out {out}: {e.strerror or e}") from None
        return
    try:
        stream = open(out, "w", newline="") if out is not None else sys.stdout
    except OSError as e:
        raise RecordsError(f"--out {out}: {e.strerror}") from None
    try:
        if fmt == "jsonl":
            for r in records:
                stream.write(json.dumps(r) + "\n")
        else:
            columns, rows = table(records)
            w = csv.DictWriter(stream, columns, lineterminator="\n")
            w.writeheader()
            w.writerows(rows)
        stream.flush()
    except BrokenPipeError:  # a reader that has read enough (| head)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    finally:
        if out is not None:
            stream.close()


def _column(pa, values: list):
    """An Arrow column of ``values``; one that mixes kinds (a number here, text there, as an edited
    record may) is written as text, each value as JSON would write it."""
    try:
        return pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return pa.array([None if v is None else v if isinstance(v, str) else json.dumps(v) for v in values])


def add_format_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--format", choices=FORMATS, default="jsonl",
                   help="jsonl (the records as kept, default), csv or parquet (flat columns; parquet needs pyarrow)")
    p.add_argument("--out", metavar="FILE", help="write there (default: standard output; parquet needs a file)")


def write_records(records: list[dict], args: argparse.Namespace) -> int:
    """The records as ``--format`` into ``--out``: 0, or 2 with the reason on standard error."""
    try:
        write(records, args.format, Path(args.out) if args.out else None)
    except RecordsError as e:
        print(f"cmpc {args.command} records: {e}", file=sys.stderr)
        return 2
    return 0
