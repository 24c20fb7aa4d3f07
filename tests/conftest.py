"""Pytest configuration: make ``tests/_helpers.py`` importable and give a seeded generator."""

import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))

from _helpers import make_generator  # noqa: E402


@pytest.fixture
def gen():
    return make_generator(0)
