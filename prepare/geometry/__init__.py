"""Bodies in space: joint sets and their mappings (``joints``), projections (``camera``), rotations
(``rotation``), the SMPL-family body models (``body``), smoothing (``smooth``) and resampling (``resample``).
Pure functions of arrays; nothing here knows of a stage."""
