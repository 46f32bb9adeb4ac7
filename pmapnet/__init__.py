"""pmapnet: the P-MapNet plug-in model (SD-prior cross-attention, HD-map prior). Filled by a later issue."""
