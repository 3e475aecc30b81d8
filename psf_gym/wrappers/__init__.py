"""Gymnasium wrappers: :class:`PSFSafetyWrapper` filters actions for full-body safety;
:class:`EndEffectorVelocityAction` gives a policy a task-space action on top of it;
:class:`GoalObservation` gives hindsight relabeling its goal-conditioned observation."""

from psf_gym.wrappers.ee_action import EndEffectorVelocityAction
from psf_gym.wrappers.goal_obs import GoalObservation
from psf_gym.wrappers.psf_safety import PSFSafetyWrapper

__all__ = ["EndEffectorVelocityAction", "GoalObservation", "PSFSafetyWrapper"]
