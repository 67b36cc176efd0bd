"""Readers for the external formats: the only code that knows raw file layouts."""
