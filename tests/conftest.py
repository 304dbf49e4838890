import os
import sys
import warnings

import pytest

# torch's TorchScript entry points are deprecated in favour of torch.export; we ship TorchScript
# deliberately, so that one FutureWarning is filtered here and in pyproject, nothing else.
warnings.filterwarnings("ignore", message=r".*TorchScript.*", category=FutureWarning)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def hub():
    """A loopback hub on a free port, in this process."""
    from lap_vehicle.bus.hub import HubThread

    with HubThread() as running:
        yield running


@pytest.fixture
def python_exe():
    return sys.executable
