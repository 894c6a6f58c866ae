"""Shared pytest setup for lapd: ROS isolation defaults and path fixtures."""
import os
import random
from pathlib import Path

import pytest

# Keep DDS traffic on this host and (unless the caller chose one) on a
# per-session domain, so concurrent test runs do not see each other.
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ['ROS_PYTHON_CHECK_FIELDS'] = '1'
if not os.environ.get('ROS_DOMAIN_ID'):
    os.environ['ROS_DOMAIN_ID'] = str(random.SystemRandom().randint(1, 100))

REPO_ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope='session')
def repo_root() -> Path:
    """Absolute path of the repository root."""
    return REPO_ROOT


@pytest.fixture(scope='session')
def config_dir() -> Path:
    """lapd_ws/config (or $LAPD_CONFIG_DIR when set)."""
    return Path(os.environ.get('LAPD_CONFIG_DIR', REPO_ROOT / 'lapd_ws' / 'config'))
