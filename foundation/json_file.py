"""Reading a JSON file that a user or an earlier stage wrote, with one clear error naming it."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from foundation.errors import InputError


def read_json(path: str | Path, what: str, missing_hint: str = "") -> Any:
    """The parsed content of `path`; InputError naming the file when it is missing (then
    `missing_hint`, e.g. which command writes it), a folder, unreadable or not valid JSON.
    `what` names the file's role ("summary.json", "faces.json", "a crop transform")."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"missing {what}" + (f" ({missing_hint})" if missing_hint else ""), path) from None
    except IsADirectoryError:
        raise InputError(f"{what} is a folder, expected a JSON file", path) from None
    except UnicodeDecodeError as err:
        raise InputError(f"{what} is not valid JSON (not UTF-8 text: {err.reason})", path) from None
    except OSError as err:
        raise InputError(f"cannot read {what}: {err.strerror or err}", path) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise InputError(f"{what} is not valid JSON ({err})", path) from None
