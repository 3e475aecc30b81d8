"""Gymnasium wrappers: :class:`PSFSafetyWrapper` filters actions for full-body safety."""

from psf_gym.wrappers.psf_safety import PSFSafetyWrapper

__all__ = ["PSFSafetyWrapper"]
