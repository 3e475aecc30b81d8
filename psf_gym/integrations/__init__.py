"""Optional integrations of psf-gym with other simulation frameworks.

Each integration is a subpackage imported explicitly (``psf_gym.integrations.robosuite``);
importing ``psf_gym`` or this package never imports a third-party simulator.
"""
