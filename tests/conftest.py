"""Shared fixtures: the built-in catalog and the real PartNet-Mobility object, built once per session."""

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

REPO = Path(__file__).resolve().parent.parent
REALDATA = REPO.parent / "shared" / "realdata" / "partnet-mobility"


@pytest.fixture(scope="session")
def catalog_assets(tmp_path_factory) -> Path:
    """All seven catalog objects built with default settings."""
    from vmao_data.assets import AssetsConfig, build_assets

    out = tmp_path_factory.mktemp("assets")
    build_assets(AssetsConfig(out=out))
    return out


@pytest.fixture(scope="session")
def realdata_root() -> Path:
    if not (REALDATA / "3763" / "mobility.urdf").is_file():
        pytest.fail(f"real PartNet-Mobility object missing: expected {REALDATA / '3763'} (shared/ beside the repo)")
    return REALDATA


@pytest.fixture(scope="session")
def real_asset(tmp_path_factory, realdata_root) -> Path:
    from vmao_data.assets import AssetsConfig, build_assets

    out = tmp_path_factory.mktemp("real")
    build_assets(AssetsConfig(out=out, partnet_root=realdata_root, ids=("3763",)))
    return out / "3763"
