"""Fixtures for the reliability tests: the tiny test city and a factory of flight rigs that cleans up."""

from __future__ import annotations

import pytest
from harness import Rig, tinycity


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    return tinycity.make_tiny_city(tmp_path_factory.mktemp("tinycity"))


@pytest.fixture
def rig(tiny_root, tmp_path):
    """`rig(params=..., relay=..., camera_relay=...)` -> a started Rig; every rig is closed after the test."""
    made = []

    def make(**kw):
        r = Rig(tiny_root, tmp_path, **kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()
