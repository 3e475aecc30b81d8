"""The contact policy: which robot geoms are protected from which scene geoms.

Manipulation needs contact, so not every geom of a robosuite scene is an obstacle:

* **Task objects** (every ``MujocoObject`` of ``env.model.mujoco_objects``: Lift's cube,
  Stack's cubes, ...) are never obstacles: they are absent from the occupancy and from the
  true distance, so the fingers (and any other part) may touch, push and grasp them.
* **Obstacles** are every other collision geom outside the robot: the arena (floor plane,
  table top, bins, pegs, ...) and the robot's mount (pedestal, controller box). robosuite's
  arena walls are visual only (they collide with nothing); the PSF grid's faces stand in
  for them (``border=True`` of the wrapper).
* **Protected** robot geoms are every collision geom of the arm links 1-7, the hand, the
  fingers and the finger pads: each is kept off every obstacle (fingers included, e.g.
  off the table). The base link 0 rests on the mount and is not protected; link 1 turns
  about the vertical axis only and belongs to the base keep-out (see :mod:`.robot`); it is
  still included in the true distance, which shows that the keep-out holds.

Self-collision is outside this policy (robosuite's own joint limits keep the Panda from
most of it).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import mujoco
import numpy as np


class ContactPolicy(NamedTuple):
    """Geom ids (into the robosuite ``MjModel``) by role, each (k,) int64.

    Attributes:
        protected: Robot geoms whose distance to every obstacle is kept positive.
        gripper: The subset of ``protected`` on the hand and fingers (hand model, finger hulls).
        fingers: The subset of ``gripper`` that may touch task objects.
        keepout: The subset of ``protected`` on link 1 (it only turns about the vertical
            axis: part of the base keep-out, not a constraint of the filter).
        base: Robot geoms of the base link (not protected; they rest on the mount).
        obstacles: Scene geoms the robot must never touch.
        task: Geoms of task objects (never obstacles).
    """

    protected: np.ndarray
    gripper: np.ndarray
    fingers: np.ndarray
    keepout: np.ndarray
    base: np.ndarray
    obstacles: np.ndarray
    task: np.ndarray

    def describe(self, model: mujoco.MjModel) -> dict[str, list[str]]:
        """Geom names per role (for logs and docs)."""
        return {k: [model.geom(int(g)).name for g in v] for k, v in self._asdict().items()}


def subtree_mask(model: mujoco.MjModel, roots) -> np.ndarray:
    """(nbody,) bool: bodies that are one of ``roots`` or descend from one."""
    mask = np.zeros(model.nbody, dtype=bool)
    mask[np.asarray(list(roots), dtype=np.int64)] = True
    parent = model.body_parentid
    # Parents precede children in MuJoCo's body order, so one pass settles every body.
    for b in range(1, model.nbody):
        mask[b] |= mask[parent[b]]
    return mask


def collision_geoms(model: mujoco.MjModel) -> np.ndarray:
    """(ngeom,) bool: geoms that take part in collisions (``contype`` or ``conaffinity``)."""
    return (model.geom_contype != 0) | (model.geom_conaffinity != 0)


def _prefixed(names: list[str], prefixes: tuple[str, ...]) -> np.ndarray:
    return np.array([bool(prefixes) and n.startswith(prefixes) for n in names], dtype=bool)


def contact_policy(env: Any, robot_index: int = 0) -> ContactPolicy:
    """Classify the geoms of a robosuite manipulation env by the policy of this module.

    Args:
        env: A robosuite ``MujocoEnv`` (after construction, so ``env.sim`` exists).
        robot_index: Which of ``env.robots`` is filtered.

    Returns:
        The :class:`ContactPolicy` of that robot in that scene.
    """
    model = env.sim.model._model
    robot = env.robots[robot_index]
    rmodel = robot.robot_model
    body_names = [model.body(b).name for b in range(model.nbody)]
    mount = getattr(rmodel, "mount", None)
    mount_prefix = (mount.naming_prefix,) if mount is not None else ()
    grippers = tuple(g.naming_prefix for g in getattr(robot, "gripper", {}).values())
    in_mount = _prefixed(body_names, mount_prefix)
    in_robot = _prefixed(body_names, (rmodel.naming_prefix, *grippers)) & ~in_mount
    in_gripper = _prefixed(body_names, grippers)
    objects = [model.body(o.root_body).id for o in getattr(env.model, "mujoco_objects", [])]
    in_task = subtree_mask(model, objects) if objects else np.zeros(model.nbody, dtype=bool)
    base_body = model.body(f"{rmodel.naming_prefix}link0").id
    link1 = model.body(f"{rmodel.naming_prefix}link1").id
    gbody = model.geom_bodyid
    coll = collision_geoms(model)
    robot_g = coll & in_robot[gbody]
    base_g = robot_g & (gbody == base_body)
    protected = robot_g & ~base_g
    gripper_g = protected & in_gripper[gbody]
    # Fingers: gripper geoms on a body that a joint moves relative to the hand.
    moved = np.zeros(model.nbody, dtype=bool)
    moved[model.jnt_bodyid] = True
    finger_bodies = subtree_mask(model, np.flatnonzero(moved & in_gripper))
    fingers = gripper_g & finger_bodies[gbody]
    task = coll & in_task[gbody]
    # Everything else collides with the robot, other robots of the scene included.
    obstacles = coll & ~in_robot[gbody] & ~in_task[gbody]
    ids = np.flatnonzero
    keepout = protected & (gbody == link1)
    return ContactPolicy(ids(protected), ids(gripper_g), ids(fingers), ids(keepout),
                         ids(base_g), ids(obstacles), ids(task))
