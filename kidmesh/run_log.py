"""The CSV logs of a training run (RUN/log.csv, RUN/val.csv): one row per logged step."""
from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from foundation.atomic import write_text_atomic


def append_row(path: Path, columns: tuple[str, ...], row: dict[str, Any]) -> None:
    """Append `row` (keys outside `columns` ignored; floats to 6 significant digits), with the
    header when the file is new."""
    new = not path.is_file()
    with open(path, "a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        if new:
            writer.writeheader()
        writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


def truncate_after(path: Path, step: int) -> None:
    """Drop rows logged after `step` (they were written after the checkpoint a resume starts from);
    the first column is the step."""
    if not path.is_file():
        return
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        return
    kept = [rows[0]] + [r for r in rows[1:] if r and int(r[0]) <= step]
    buffer = io.StringIO()
    csv.writer(buffer).writerows(kept)
    write_text_atomic(path, buffer.getvalue())
