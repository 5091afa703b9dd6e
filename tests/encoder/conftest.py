"""Fixtures shared by the encoder tests."""

import pytest

from encoder.studio import StudioConfig, render_sequence


@pytest.fixture(scope="session")
def studio16():
    """A 16-frame studio sequence (the procedural gait), rendered once per test session."""
    return render_sequence(StudioConfig(frames=16))
