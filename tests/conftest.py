import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # tests/reference_sim.py

from workbench.machine import load_machine  # noqa: E402

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="session")
def spec():
    """The reference machine (datasets/machines/reference_machine.toml)."""
    return load_machine()
