"""Turn action-recognition recordings into clean multi-action motion shards."""

__version__ = "0.1.0"
