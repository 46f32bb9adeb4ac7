"""OpenStreetMap extraction: category presets, readers (pyosmium, vector files), the extract job."""
