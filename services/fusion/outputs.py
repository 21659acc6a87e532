"""The engine's outputs as bus messages: one drain for the live service and ``fusion offline``.

The engine appends ``("nav", fields)`` and ``("aid", name, fields)``;
:class:`OutputStamper` turns them into NavState (on ``nav/{fused|ins}``) and
AidReport (on ``nav/aid/{aid}``) messages with ``v``, ``unit``, ``src`` and a
``seq`` per key, so live and offline give the same messages for the same
engine outputs.
"""

from __future__ import annotations

from collections.abc import Iterator

from bus_schema import keys
from bus_schema.messages import AidReport, NavState


class OutputStamper:
    """(key, message) for each engine output, ``seq`` counted per key."""

    def __init__(self, prefix: str, unit: str, src: str, source: str):
        self.prefix, self.unit, self.src = prefix, unit, src
        self.nav_key = keys.nav(prefix, unit, source)
        self._aid_keys: dict[str, str] = {}
        self._seq: dict[str, int] = {}

    def _next(self, key: str) -> int:
        n = self._seq.get(key, 0)
        self._seq[key] = n + 1
        return n

    def messages(self, outputs) -> Iterator[tuple[str, NavState | AidReport]]:
        for item in outputs:
            if item[0] == "nav":
                key = self.nav_key
                yield key, NavState(v=1, unit=self.unit, src=self.src, seq=self._next(key), **item[1])
            else:
                name = item[1]
                key = self._aid_keys.get(name)
                if key is None:
                    key = self._aid_keys[name] = keys.aid(self.prefix, self.unit, name)
                yield key, AidReport(v=1, unit=self.unit, src=self.src, seq=self._next(key), **item[2])
