"""A compact trainer for RTVAE-Multi (Briq et al.) and its ACTOR baselines, reading prepare's shards."""
