"""Shared fixtures: one small real dataset store, generated once per test session."""

from __future__ import annotations

import pytest

SMALL_N, SMALL_SEED = 10, 3  # seed 3's first 10 problems: 9 converge, 1 is infeasible (T/W < 1)


@pytest.fixture(scope="session")
def small_store(tmp_path_factory):
    """An uninterrupted local run of `generate`, the store other runs must reproduce."""
    from trajdiffuser.dataset import GenerateConfig, TrajectoryStore, generate

    out = tmp_path_factory.mktemp("small_store") / "data"
    generate(GenerateConfig(n=SMALL_N, seed=SMALL_SEED, out=out, workers=2))
    return TrajectoryStore.open(out)
