"""JSON request text parsed strictly: a key given twice in one object is an error, not the last
value silently taken (Python's default)."""

import json


def loads_strict(text: str | bytes) -> object:
    """``json.loads`` that raises ``ValueError`` naming a key given twice in one object (and
    ``json.JSONDecodeError``, a ``ValueError`` too, for text that is not JSON)."""
    return json.loads(text, object_pairs_hook=_unique_keys)


def _unique_keys(pairs: list[tuple[str, object]]) -> dict[str, object]:
    seen: dict[str, object] = {}
    for key, value in pairs:
        if key in seen:
            raise ValueError(f"key {key!r} is given twice in one object")
        seen[key] = value
    return seen
