"""CSV tables read by column name, with errors that name the file and what is missing."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

from unipr3d_jax.data.records import DatasetError

_TRUE, _FALSE = {"true", "1"}, {"false", "0"}


def read_csv(path: Path, required: tuple[str, ...]) -> dict[str, list[str]]:
    """Columns of a CSV as lists of strings; raises if the file or a required column is missing."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing")
    with path.open("rb") as raw:  # a local file or a bucket object; a byte-order mark (spreadsheets) is dropped
        text = raw.read().decode("utf-8-sig")
    with io.StringIO(text, newline="") as f:
        reader = csv.DictReader(f)
        header = reader.fieldnames or []
        missing = [c for c in required if c not in header]
        if missing:
            raise DatasetError(f"{path}: missing column(s) {missing}; the header is {header}")
        columns: dict[str, list[str]] = {c: [] for c in header}
        for line, row in enumerate(reader, start=2):
            if None in row or any(v is None for v in row.values()):
                raise DatasetError(f"{path}:{line}: expected {len(header)} fields")
            for c in header:
                columns[c].append(row[c])
    return columns


def as_bool(values: list[str], path: Path, column: str) -> list[bool]:
    out = []
    for i, v in enumerate(values):
        lowered = v.strip().lower()
        if lowered not in _TRUE | _FALSE:
            raise DatasetError(f"{path}: column {column!r} row {i} is {v!r}, expected True or False")
        out.append(lowered in _TRUE)
    return out


def as_numbers(values: list[str], path: Path, column: str, kind=float) -> list:
    """The column as numbers; a value that is not one, or not finite, is refused naming its row."""
    out = []
    for i, v in enumerate(values):
        try:
            number = kind(v)
        except ValueError:
            raise DatasetError(f"{path}: column {column!r} row {i} is {v!r}, expected a number") from None
        if not math.isfinite(number):
            raise DatasetError(f"{path}: column {column!r} row {i} is {v!r}, expected a finite number")
        out.append(number)
    return out


def check_unique(values: list[str], path: Path, column: str) -> None:
    """Refuses a column whose values must identify rows but repeat (a duplicated row)."""
    first = {}
    for i, v in enumerate(values):
        if v in first:
            raise DatasetError(f"{path}: column {column!r} repeats {v!r} in rows {first[v]} and {i} (a duplicated "
                               "row?)")
        first[v] = i
