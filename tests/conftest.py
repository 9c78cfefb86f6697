"""Shared fixtures: the built-in tracks, loaded once per test session."""

import pytest

from hwysim.track import load_track


@pytest.fixture(scope="session")
def train_track():
    return load_track("train")


@pytest.fixture(scope="session")
def eval_track():
    return load_track("eval")
