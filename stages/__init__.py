"""The stage parameters, shipped with the package as ``prepare._stages`` (TOML files only)."""
