"""Grasp orders (paper 4.2 and appendix C): which parts are grasped together, and in what order.

Pure Python, so that the dataset schema (one scan per grasp group) and the control stack share
one definition without the dataset importing MuJoCo.
"""

from __future__ import annotations

ORDERS = ("sequential", "parallel", "sequential-parallel")


def grasp_groups(order: str, n_parts: int) -> list[list[int]]:
    """Groups of *part* indices grasped together, in order (part 0 is the root)."""
    if order == "sequential":
        return [[k] for k in range(n_parts)]
    if order == "parallel":
        return [list(range(n_parts))]
    if order == "sequential-parallel":
        return [[0], list(range(1, n_parts))]
    raise ValueError(f"unknown grasp order {order!r}; one of {', '.join(ORDERS)}")


def group_of_part(order: str, n_parts: int) -> list[int]:
    """[P] the index of the grasp group that grasps each part."""
    out = [0] * n_parts
    for g, parts in enumerate(grasp_groups(order, n_parts)):
        for p in parts:
            out[p] = g
    return out
