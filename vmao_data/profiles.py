"""Task profiles: where the arms stand, where the object is placed and what the goal asks for.

A profile is part of the scene config (``SceneConfig.profile``), of every dataset's provenance and
of every benchmark row. Two are defined:

``paper`` (default) — the paper's environment (4.1, appendix), with the numbers of the
  robosuite-based environment code its first author published for this task family (see
  ``shared/DESIGN.md``, "The paper's environment"):

  - arms 0 and 1 behind the table's -x edge, facing +x, 0.8 m apart (y = -/+0.4); for laptops both
    0.25 m further back; a third arm (three-part object) faces them from the +x side;
  - pliers (and any category without its own entry): x, y uniform in +-0.1 m about the table
    centre, yaw uniform in +-15 deg about the task orientation, joints uniform in their range;
  - laptops: near the robot-side table edge, the base's front overhanging it (the environment
    places the laptop at x in [-0.32, -0.30] with the edge at x = -0.4: for our laptops that is a
    3-5 cm overhang of the base front, which we use directly so that objects whose origin sits
    elsewhere land the same way), y in +-0.1 m, yaw in +-7.5 deg, screen open more than halfway
    (the open half of the joint range);
  - three sticks (appendix: random positions and joint angles): placed like pliers, the joint
    values redrawn until the sticks' grasp regions are 4 cm apart (a stick lying across another
    leaves the lower one nowhere to be pinched);
  - goal: x, y drawn like the placement, lifted 0.1-0.2 m, turned 15 deg about a uniformly random
    axis, new joint values drawn like the placement; raised until no point is lower than 2 cm
    above the table.

``tabletop`` — the harder variant used before: arms 0.5 m apart, the object within +-8 cm of the
  table centre at any yaw, the goal a small rigid motion on the table (+-6 cm, +-0.5 rad yaw).

*Task orientation.* PartNet-Mobility objects come in arbitrary model orientations (the real
pliers 100144 lie with their handles along +x, our catalog pliers along +y), so "about the
object's model orientation" is read as: about the yaw that turns the object's grasp region towards
the arms (``Placement.face_arms``) — the handles of pliers, the front of a laptop's base.
"""

from __future__ import annotations

import dataclasses
import math

DEG = math.pi / 180.0


@dataclasses.dataclass(frozen=True)
class Placement:
    """How the object's initial configuration is drawn (metres, radians, world frame)."""

    x: tuple[float, float] = (-0.1, 0.1)  # object frame origin; with ``overhang``: ignored
    y: tuple[float, float] = (-0.1, 0.1)
    yaw: tuple[float, float] = (-15 * DEG, 15 * DEG)  # about the task orientation
    face_arms: bool = True  # turn the grasp region towards the arms (task orientation); else yaw 0
    overhang: tuple[float, float] | None = None  # root part's front beyond the robot-side table edge
    open_fraction: tuple[float, float] = (0.0, 1.0)  # of each joint range, counted from its closed end
    joint_margin: float = 0.0  # fraction of the range kept away from both limits
    part_gap: float = 0.0  # m kept between different parts' grasp regions (table plane); 0: not checked
    goal_same_side: bool = False  # the goal's joint values keep the initial ones' signs (parts keep their order)


@dataclasses.dataclass(frozen=True)
class Goal:
    """How the goal configuration is drawn from the initial one."""

    lifted: bool = True
    lift: tuple[float, float] = (0.1, 0.2)  # m above the initial resting height (lifted goals)
    tilt: float = 15 * DEG  # rotation about a uniformly random axis (lifted goals)
    min_clearance: float = 0.02  # lifted goals: raised until no point is lower than this above the table
    shift: float = 0.06  # on-table goals: xy translation up to this (each axis)
    yaw: float = 0.5  # on-table goals: yaw change up to this


@dataclasses.dataclass(frozen=True)
class TaskProfile:
    name: str
    arm_spacing: float  # y distance between arms 0 and 1
    placement: dict[str, Placement]  # category -> placement; "*" for any other category
    goal: Goal
    setback: dict[str, float] = dataclasses.field(default_factory=dict)  # category -> extra -x of arms 0, 1

    def placement_for(self, category: str) -> Placement:
        return self.placement.get(category, self.placement["*"])

    def setback_for(self, category: str) -> float:
        return self.setback.get(category, 0.0)


PAPER = TaskProfile(
    name="paper",
    arm_spacing=0.8,
    placement={
        "*": Placement(),
        "Laptop": Placement(yaw=(-7.5 * DEG, 7.5 * DEG), overhang=(0.03, 0.05), open_fraction=(0.5, 1.0)),
        # Sticks on one axis: random angles, but not lying across each other where they are grasped;
        # the goal keeps each stick on its side of the one below: a stick held from above cannot pass
        # over the stick under it (the fingers reach 1.6-2.1 cm below the pads, the sticks are stacked
        # 0.9 mm apart), so a goal across it has no grasp that reaches it.
        "Sticks": Placement(part_gap=0.04, goal_same_side=True),
    },
    goal=Goal(),
    setback={"Laptop": 0.25},
)

TABLETOP = TaskProfile(
    name="tabletop",
    arm_spacing=0.5,
    placement={"*": Placement(x=(-0.08, 0.08), y=(-0.08, 0.08), yaw=(-math.pi, math.pi), face_arms=False,
                              joint_margin=0.05)},
    goal=Goal(lifted=False),
)

PROFILES = {p.name: p for p in (PAPER, TABLETOP)}


def get_profile(name: str) -> TaskProfile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown task profile {name!r}; known: {', '.join(PROFILES)}") from None
