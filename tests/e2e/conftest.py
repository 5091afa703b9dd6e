"""Fixtures of the end-to-end tests."""

from __future__ import annotations

import pytest

from tests.e2e.procs import Processes


@pytest.fixture
def procs(tmp_path):
    """A group of real bapcast processes (logs under the test's tmp_path), all stopped after."""
    group = Processes(tmp_path / "logs")
    yield group
    group.close()
