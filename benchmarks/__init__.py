"""Benchmarks, run as ``python -m benchmarks [NAME ...] --out FILE.json``.

Each benchmark is a function registered with :func:`register` that returns a list of
:class:`Result` rows. Speed and memory are measured here, never asserted in tests.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

REGISTRY: dict[str, Callable[[], list["Result"]]] = {}


@dataclasses.dataclass
class Result:
    """One measured figure; ``reference`` and ``ratio`` when a reference ran in the same process."""

    name: str
    value: float
    unit: str
    reference: float | None = None
    ratio: float | None = None
    details: dict | None = None


def register(name: str):
    """Decorator: add a benchmark function under ``name``."""

    def deco(fn: Callable[[], list[Result]]):
        REGISTRY[name] = fn
        return fn

    return deco
