"""Fixtures for the services tests: one short real SUMO run shared by the detection tests."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def short_highway_run(tmp_path_factory: pytest.TempPathFactory):
    """Three simulated minutes of the highway scenario (real SUMO), loaded."""
    from loadtest.scenarios import builtin_world
    from loadtest.simulate import load_run, simulate

    out = tmp_path_factory.mktemp("detect-sim") / "highway"
    simulate(builtin_world("highway"), 3.0, seed=3, out=out, progress=False)
    return load_run(out)


@pytest.fixture()
def fresh_settings():
    """The process's settings read anew from the environment the test sets (the cache of
    `get_settings` cleared before and after it); call the returned function to read them again."""
    from services.settings import get_settings

    get_settings.cache_clear()
    yield get_settings.cache_clear
    get_settings.cache_clear()
