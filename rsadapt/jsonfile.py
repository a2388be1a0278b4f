"""Reading JSON files users give rsadapt (cards, stats, configs): one-line errors naming the file."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .errors import RsadaptError


def parse_json(text: str, where: str) -> Any:
    try:
        return json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise RsadaptError(f"{where}: invalid JSON: {' '.join(str(exc).split())[:200]}") from None


def read_json(path: str | Path, what: str = "JSON file", *, require_object: bool = False) -> Any:
    """The parsed content of ``path``; ``what`` names the file's role in the messages (``model card``,
    ``stats``…). With ``require_object`` anything but a JSON object is an error too."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise RsadaptError(f"{path}: cannot read {what}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise RsadaptError(f"{path}: not a JSON text file (invalid UTF-8 at byte {exc.start})") from None
    data = parse_json(text, str(path))
    if require_object and not isinstance(data, dict):
        raise RsadaptError(f"{path}: a {what} must be a JSON object, got {type(data).__name__}")
    return data
