import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

CONFIG = ROOT / "config"


@pytest.fixture(scope="session")
def planar_rig():
    from cdpr_rt.config import load_rig
    return load_rig(CONFIG / "paper_planar4.toml")


@pytest.fixture(scope="session")
def spatial_rig():
    from cdpr_rt.config import load_rig
    return load_rig(CONFIG / "spatial8.toml")
