"""Settings in one place: data directory, defaults shared by the commands.

The data directory holds the default SD-map stores (one per city) that ``sdprior extract`` writes when
no ``--out`` is given and that ``sdprior rasterize --city`` reads. It is, in order of precedence:
``$SDPRIOR_DATA_DIR``, ``$XDG_DATA_HOME/sdprior``, ``~/.local/share/sdprior``.
"""

from __future__ import annotations

import os
from pathlib import Path

#: Margin (metres) added around a city's extent when extracting: enough for a 240 x 60 m patch
#: centred on the map edge (half-diagonal of 240 x 60 m is 123.7 m), with room to spare.
DEFAULT_MARGIN_M = 250.0

#: Cities without a known extent (the Argoverse 2 cities, user cities without ``extent``): an extraction
#: source must have data within this distance (metres, east or north) of the city origin, else it does not
#: cover the city and the extraction fails. The ways are not clipped to this box.
COVERAGE_RADIUS_M = 50_000.0

#: Default category preset of ``sdprior extract``.
DEFAULT_PRESET = "pmapnet"

#: Default raster configuration (P-MapNet's 120 x 60 m at 0.3 m, 5 px lines).
DEFAULT_RANGE_M = (120.0, 60.0)
DEFAULT_RESOLUTION_M = 0.3
DEFAULT_THICKNESS_PX = 5

#: SD-prior channel modes of ``sdprior.rasterize`` (see its docstring) and the default one
CHANNEL_MODES = ("skeleton", "category", "direction", "distance")
DEFAULT_CHANNELS = "skeleton"

#: heading classes of the ``direction`` SD mode and of the HD direction targets (HDMapNet: 36 x 10°)
N_DIRECTION_CLASSES = 36

#: truncation distance (metres) of the ``distance`` SD mode
DEFAULT_MAX_DISTANCE_M = 10.0


def data_dir() -> Path:
    """Directory of sdprior's default stores (not created here)."""
    explicit = os.environ.get("SDPRIOR_DATA_DIR")
    if explicit:
        return Path(explicit).expanduser()
    xdg = os.environ.get("XDG_DATA_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".local" / "share"
    return base / "sdprior"


def default_store_path(city: str) -> Path:
    """Default SD-map store of a city: ``<data_dir>/sdmaps/<city>.parquet``."""
    return data_dir() / "sdmaps" / f"{city}.parquet"
