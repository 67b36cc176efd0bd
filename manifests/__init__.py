"""The dataset layouts and manifest schemas, shipped with the package as ``prepare._manifests`` (data only)."""
