"""The one colour key of every picture sdprior and pmapnet draw (BGR tuples, as OpenCV takes them).

A thing has the same colour in every picture, whether it is the base raster or an overlay: the HD classes
(HDMapNet's own plots colour divider red, ped_crossing blue, boundary green, and so do we), the SD prior in
greys and yellow (the OSM categories), the ego vehicle in cyan. LiDAR points are coloured by a colour map
(height or intensity), which uses none of the class colours' hues at full saturation.
"""

from __future__ import annotations

from collections.abc import Sequence

#: a BGR colour (OpenCV's channel order), 0..255 each
BGR = tuple[int, int, int]

#: HD-map classes (:data:`sdprior.classes.CLASSES`): ground truth and predictions alike
HD_CLASS_BGR: dict[str, BGR] = {
    "divider": (60, 60, 255),  # red
    "ped_crossing": (255, 120, 40),  # blue
    "boundary": (80, 220, 80),  # green
}
#: an HD map drawn as one plane (all classes together)
HD_BGR: BGR = (0, 140, 255)  # orange

#: SD prior lines drawn as one plane (all categories together)
SD_BGR: BGR = (235, 235, 235)  # light grey
#: SD prior categories (:data:`sdprior.osm.categories.CATEGORIES`)
SD_CATEGORY_BGR: dict[str, BGR] = {
    "road": (235, 235, 235),  # light grey
    "link": (0, 215, 255),  # yellow
    "special": (170, 170, 170),  # mid grey
    "service": (120, 120, 120),  # dark grey
}
#: SD lines after an alignment fit, drawn beside the SD lines as read (:data:`SD_BGR`)
SD_ALIGNED_BGR: BGR = (255, 0, 255)  # magenta

#: ground-truth vectors drawn over a prediction (the prediction keeps its class colours)
GT_LINE_BGR: BGR = (255, 255, 255)  # white

EGO_BGR: BGR = (255, 255, 0)  # cyan
BACKGROUND_BGR: BGR = (40, 40, 40)
TEXT_BGR: BGR = (255, 255, 255)

#: OpenCV colour map of LiDAR points by height or intensity (``cv2.COLORMAP_VIRIDIS``; the number, so that
#: this module needs no OpenCV import)
POINTS_COLORMAP: int = 16

# channels with no name in the key (e.g. "channel 3" of a user's own raster), in this order
_OTHER_BGR: tuple[BGR, ...] = ((255, 100, 100), (200, 120, 255), (0, 200, 255), (120, 255, 120), (255, 120, 0))

_NAMED: dict[str, BGR] = {
    **SD_CATEGORY_BGR,
    **HD_CLASS_BGR,
    "SD road centre line": SD_BGR,
    "SD prior": SD_BGR,
    "HD map": HD_BGR,
}


def colours_for(names: Sequence[str]) -> list[BGR]:
    """One colour per channel name: the key's where it has one, else the next unused of a fixed list."""
    spare = [c for c in _OTHER_BGR if c not in {_NAMED.get(n) for n in names}]
    out: list[BGR] = []
    for name in names:
        known = _NAMED.get(name)
        if known is not None:
            out.append(known)
        else:
            out.append(spare.pop(0) if spare else (255, 255, 255))
    return out
