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


# hypothesis: `HYPOTHESIS_PROFILE=thorough` multiplies the examples of every property test by 20
try:
    import os

    from hypothesis import settings

    settings.register_profile("thorough", max_examples=2000, deadline=None)
    if os.environ.get("HYPOTHESIS_PROFILE"):
        settings.load_profile(os.environ["HYPOTHESIS_PROFILE"])
except ImportError:  # pragma: no cover
    pass
