"""The typed CSV reader of the CSV-based loaders (Argoverse 1, INTERACTION)."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.csv as pacsv

from edge_pred.errors import SceneError


def read_csv_table(path: Path, columns: tuple[str, ...], column_types: dict, what: str):
    """A CSV file as a pyarrow Table with the given column types; SceneError naming the file when it cannot be
    parsed (`what` says which kind of file was expected), lacks one of `columns` or has no rows."""
    name = str(path)
    try:
        table = pacsv.read_csv(path, convert_options=pacsv.ConvertOptions(column_types=column_types))
    except (pa.ArrowException, OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{name}: not a readable {what} ({exc})") from None
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise SceneError(f"{name}: missing column(s) {', '.join(missing)}")
    if table.num_rows == 0:
        raise SceneError(f"{name}: no rows")
    return table
