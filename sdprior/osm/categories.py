"""Highway categories and presets (OSM wiki, Map features -> Highway).

Each highway value belongs to one category: ``road``, ``link``, ``special`` or ``service``. A preset is
a set of highway values to keep:

``pmapnet`` (default)
    The list P-MapNet's code filters with, as intended: its missing comma fused
    ``'tertiary_link' 'living_street'`` into one string and silently dropped both; here both are kept.
    Motorways are not in it (as in P-MapNet).
``osm-roads``
    Every road, link road and special road type of the OSM wiki except ``service``.

``service`` is added by ``include_service=True``; ``include``/``exclude`` adjust any preset.
"""

from __future__ import annotations

from collections.abc import Iterable

from ..errors import CategoryError

ROADS = ("motorway", "trunk", "primary", "secondary", "tertiary", "unclassified", "residential")
LINK_ROADS = ("motorway_link", "trunk_link", "primary_link", "secondary_link", "tertiary_link")
SPECIAL_ROADS = (
    "living_street",
    "pedestrian",
    "track",
    "bus_guideway",
    "escape",
    "raceway",
    "road",
    "busway",
)
SERVICE = ("service",)

#: category of every highway value sdprior knows
CATEGORY_OF: dict[str, str] = {
    **{h: "road" for h in ROADS},
    **{h: "link" for h in LINK_ROADS},
    **{h: "special" for h in SPECIAL_ROADS},
    **{h: "service" for h in SERVICE},
}

#: category names in channel order (``channels="category"`` rasters use this order)
CATEGORIES = ("road", "link", "special", "service")

PRESETS: dict[str, tuple[str, ...]] = {
    "pmapnet": (
        "trunk",
        "primary",
        "secondary",
        "tertiary",
        "unclassified",
        "residential",
        "trunk_link",
        "primary_link",
        "secondary_link",
        "tertiary_link",
        "living_street",
        "road",
    ),
    "osm-roads": ROADS + LINK_ROADS + SPECIAL_ROADS,
}


def category_of(highway: str) -> str:
    """Category (road/link/special/service) of a highway value; ``special`` for unknown values."""
    return CATEGORY_OF.get(highway, "special")


def resolve_categories(
    preset: str = "pmapnet",
    include_service: bool = False,
    include: Iterable[str] = (),
    exclude: Iterable[str] = (),
) -> tuple[str, ...]:
    """Sorted highway values selected by a preset and adjustments.

    ``include``/``exclude`` take highway values or category names (``road``, ``link``, ``special``,
    ``service``); an unknown preset or name raises :class:`CategoryError` naming the parameter.
    """
    if preset not in PRESETS:
        raise CategoryError(f"unknown preset {preset!r}; known presets: {', '.join(PRESETS)}")
    selected = set(PRESETS[preset])
    if include_service:
        selected |= set(SERVICE)
    selected |= _expand(include, "include")
    selected -= _expand(exclude, "exclude")
    if not selected:
        raise CategoryError("the category selection is empty (check exclude)")
    return tuple(sorted(selected))


def _expand(names: Iterable[str], parameter: str) -> set[str]:
    out: set[str] = set()
    for raw in names:
        name = raw.strip()
        if not name:
            continue
        if name in CATEGORIES:
            out |= {h for h, c in CATEGORY_OF.items() if c == name}
        elif name in CATEGORY_OF:
            out.add(name)
        else:
            import difflib

            close = difflib.get_close_matches(name, list(CATEGORY_OF) + list(CATEGORIES), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise CategoryError(f"{parameter}: unknown highway category {name!r}{hint}")
    return out
