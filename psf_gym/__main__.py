"""``python -m psf_gym``: the ``psf-gym`` command."""

from psf_gym.agents.cli import main

raise SystemExit(main())
