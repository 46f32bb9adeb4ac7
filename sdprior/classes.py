"""The HD-map classes, in channel order (HDMapNet/P-MapNet): divider, ped_crossing, boundary.

Ground truth rasters have one plane per class in this order; model outputs add a background channel
in front (``bg, divider, ped_crossing, boundary``).
"""

from __future__ import annotations

#: HD-map classes in channel order
CLASSES: tuple[str, ...] = ("divider", "ped_crossing", "boundary")

#: number of HD classes (N_c)
N_CLASSES = len(CLASSES)
