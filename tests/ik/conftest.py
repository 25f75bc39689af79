"""Shared fixtures: one compiled solver per pytest run, its C cache in a temporary folder."""

from pathlib import Path

import pytest

from uvta.ik import SharpaIK

# The vendor description beside the repository (read-only reference for cross-checks).
_REFERENCE_URDF = (
    Path(__file__).resolve().parents[2].parent
    / "shared"
    / "reference"
    / "sharpa_wave_right"
    / "right_sharpa_wave_kin.urdf"
)


@pytest.fixture(scope="session")
def reference_urdf() -> Path:
    """The vendor's URDF, or skip when the reference folder is not beside the repository."""
    if not _REFERENCE_URDF.exists():
        pytest.skip("the vendor URDF is not in ../shared/reference/ beside the repository")
    return _REFERENCE_URDF


@pytest.fixture(scope="session")
def ik_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A compile cache for this pytest run only."""
    return tmp_path_factory.mktemp("ik-cache")


@pytest.fixture(scope="session")
def solver(ik_cache: Path) -> SharpaIK:
    """The default solver, compiled once."""
    return SharpaIK(cache_dir=ik_cache)
