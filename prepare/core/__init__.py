"""What every part stands on: the error taxonomy (``errors``), settings and their checks (``params``), dataset
layouts (``layout``), atomic writes, fingerprints and folder generations (``manifest``), and where per-video
work runs (``executor``: a process pool or Dask)."""
