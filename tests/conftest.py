"""Shared test fixtures."""

from __future__ import annotations

import pytest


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
