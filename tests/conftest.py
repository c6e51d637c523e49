from pathlib import Path

import pytest

from decoupled_gaussian.runtime import configure_runtime

configure_runtime()

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture
def fox_dir() -> Path:
    """The real fox capture from ../shared/data; skips when ../shared is absent."""
    path = SHARED / "data" / "fox"
    if not (path / "transforms.json").exists():
        pytest.skip("../shared/data/fox is not available")
    return path
