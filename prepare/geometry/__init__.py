"""Bodies in space: joint sets and their mappings (``joints``), projections (``camera``), rotations
(``rotation``), the SMPL-family body models (``body``), smoothing (``smooth``), resampling (``resample``) and
vector lengths (``vectors``).
Pure functions of arrays; nothing here knows of a stage."""
