"""Shared test fixtures."""

from __future__ import annotations

import os
import warnings

import pytest
from hypothesis import settings

from psf_gym._numba_cache import serialize_cache_saves

# HYPOTHESIS_PROFILE=ci (set by .ci/run): the property tests draw the same examples on every
# run, so a landing is not decided by a random draw (a draw that fails there is a bug older
# than the change under test). Local runs keep drawing new examples: that is where rare
# inputs turn up (session 9's degenerate triangle).
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

# The xdist workers compile what the warm-up left out, at times the same kernels at once:
# their numba cache saves must not interleave (psf_gym._numba_cache).
serialize_cache_saves()


@pytest.fixture
def record_calls(monkeypatch):
    """``record_calls(module, name)`` wraps ``module.name`` for the test and returns the list
    every one of its return values is appended to."""

    def install(module, name: str) -> list:
        seen = []
        real = getattr(module, name)

        def spy(*args, **kwargs):
            out = real(*args, **kwargs)
            seen.append(out)
            return out

        monkeypatch.setattr(module, name, spy)
        return seen

    return install


def pytest_collection_modifyitems(config, items):
    # PSF_GYM_FAST=1 (set by .ci/run) skips the tests marked slow: each is covered by a
    # benchmark script whose results the README reports.
    if os.environ.get("PSF_GYM_FAST") != "1":
        return
    skip = pytest.mark.skip(reason="slow test skipped with PSF_GYM_FAST=1; see its benchmark")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.hookimpl(tryfirst=True)
def pytest_sessionstart(session):
    # Under xdist, compile the numba kernels once, in two processes, before the workers
    # start (xdist starts them in its own, trylast, sessionstart): otherwise both workers
    # compile the same kernels on a fresh checkout, minutes each. Warm caches: a few seconds.
    config = session.config
    if not config.pluginmanager.hasplugin("dsession") or os.environ.get("PSF_GYM_NO_WARMUP"):
        return
    from psf_gym.warmup import warm_up

    try:
        times = warm_up()
    except RuntimeError as err:  # the workers then compile what they need themselves
        warnings.warn(f"numba warm-up failed: {err}", stacklevel=1)
        return
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        reporter.write_line("numba warm-up: " + ", ".join(f"{k} {v:.0f} s"
                                                          for k, v in times.items()))
