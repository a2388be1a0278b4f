import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
US3D = SHARED / "data" / "us3d-jax"
CONES = SHARED / "data" / "middlebury-cones"
REFERENCE = SHARED / "reference"

os.environ.setdefault("MPLBACKEND", "Agg")
# tests/cars run in .venv-cars (`make test-cars` sets RSADAPT_REQUIRE_CARS=1): there a CARS that does not import
# is an error, not the skip every tests/cars module takes elsewhere (tests/cars/README.md).
if os.environ.get("RSADAPT_REQUIRE_CARS") == "1":
    try:
        import cars.core  # noqa: F401
    except ImportError as exc:  # pragma: no cover - a broken .venv-cars
        raise pytest.UsageError(f"RSADAPT_REQUIRE_CARS=1 but CARS does not import: {exc}") from exc
# The user zoo (~/.local/share/rsadapt/zoo) is on the zoo search path: keep the tester's own out of the tests.
os.environ["XDG_DATA_HOME"] = str(Path(__import__("tempfile").mkdtemp(prefix="rsadapt-test-data-")))


def require(path: Path) -> Path:
    """Skip the calling test when a shared/ resource is absent (a user's fresh clone has no shared/)."""
    if not path.exists():
        pytest.skip(f"shared data not available: {path} (only present beside the project checkout)")
    return path


@pytest.fixture
def us3d_dir() -> Path:
    return require(US3D)


@pytest.fixture
def cones_dir() -> Path:
    return require(CONES)


@pytest.fixture
def reference_dir() -> Path:
    return require(REFERENCE)


@pytest.fixture
def one_thread():
    """Golden references were made with one thread: one thread in the test too, restored afterwards."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
