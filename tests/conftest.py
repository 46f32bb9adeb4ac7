"""Shared test fixtures: paths of the committed fixture data, an isolated sdprior data directory."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import settings

# deterministic property tests: the same examples on every run and machine
settings.register_profile("sdprior", derandomize=True, deadline=None, print_blob=True)
settings.load_profile("sdprior")

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "fixtures"
BOSTON_PBF = FIXTURES / "osm" / "boston-seaport.osm.pbf"
BOSTON_SHP = FIXTURES / "osm" / "boston-seaport.shp"
AV2_SD = FIXTURES / "av2_sd"
AV2_LOG = FIXTURES / "av2" / "val" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
NUSCENES_ROOT = FIXTURES / "nuscenes"


@pytest.fixture(autouse=True)
def _isolated_data_dir(tmp_path_factory, monkeypatch):
    """Default stores go to a per-session temporary directory, never to the user's home."""
    monkeypatch.setenv("SDPRIOR_DATA_DIR", str(tmp_path_factory.getbasetemp() / "sdprior-data"))


@pytest.fixture(scope="session")
def boston_store(tmp_path_factory) -> Path:
    """The default-preset Boston Seaport store, extracted once per test session."""
    from sdprior.osm.extract import extract

    out = tmp_path_factory.mktemp("stores") / "boston-seaport.parquet"
    extract(city="boston-seaport", osm=BOSTON_PBF, out=out)
    return out


@pytest.fixture(scope="session")
def boston_sdmap(boston_store):
    """The Boston Seaport store, loaded."""
    from sdprior.store import load_sdmap

    return load_sdmap(boston_store)
