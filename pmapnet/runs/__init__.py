"""What a run is, apart from how it is trained: its directory (:mod:`.layout`), its checkpoint format
(:mod:`.checkpoint`) and its kind (:mod:`.kinds`)."""
