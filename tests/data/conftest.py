"""Shared fixtures of the data-layer tests: random but valid episodes."""

import pytest

from episode_factory import random_episode


@pytest.fixture
def make_episode():
  return random_episode
