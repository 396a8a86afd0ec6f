"""Tests run in float64 (as optimistix's do); float32 checks use ``jax.enable_x64(False)``."""

import os

import jax
import pytest

jax.config.update("jax_enable_x64", True)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def default_scene_path():
    return os.path.join(ROOT, "jaxrt", "scenes", "default.json")
