"""Zenoh-style key expression matching for filtering recorded keys (no Zenoh session needed).

``*`` matches exactly one non-empty chunk, ``**`` any number of chunks (also none), a chunk may
contain ``*`` as a wildcard inside it (``robot/st*``). ``sightline/**`` matches ``sightline`` too.
"""

from __future__ import annotations

import fnmatch
from functools import lru_cache


@lru_cache(maxsize=1024)
def key_matches(pattern: str, key: str) -> bool:
    """True if the concrete ``key`` is included in the key expression ``pattern``."""
    return _match(tuple(pattern.strip("/").split("/")), tuple(key.strip("/").split("/")))


def _match(pat: tuple[str, ...], key: tuple[str, ...]) -> bool:
    if not pat:
        return not key
    head, rest = pat[0], pat[1:]
    if head == "**":
        return any(_match(rest, key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    if head == "*":
        return bool(key[0]) and _match(rest, key[1:])
    if "*" in head:
        return fnmatch.fnmatchcase(key[0], head.replace("[", "[[]")) and _match(rest, key[1:])
    return head == key[0] and _match(rest, key[1:])
