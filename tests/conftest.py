import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # tests/reference_sim.py

import workbench.driver  # noqa: E402,F401 - the pipeline steps installed, as the CLI installs them
from workbench.machine import load_machine  # noqa: E402

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="session")
def spec():
    """The reference machine (datasets/machines/reference_machine.toml)."""
    return load_machine()


# hypothesis: the default run is derandomized (the same examples every run: the README's test
# command and CI are reproducible); `HYPOTHESIS_PROFILE=thorough` draws 2000 fresh random examples
# per property test (where new failures are found: run it after touching the readers)
try:
    import os

    from hypothesis import settings

    settings.register_profile("reproducible", derandomize=True)
    settings.register_profile("thorough", max_examples=2000, deadline=None, derandomize=False)
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "reproducible"))
except ImportError:  # pragma: no cover
    pass
