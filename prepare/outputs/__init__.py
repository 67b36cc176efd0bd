"""What the tool writes for others to read: the shard format and its reader (``shards``), the PyTorch dataset
over a shard folder (``dataset``), motion export (``export``: npz, BVH, AMASS, meshes), the HTML report's pages
and plots (``pages``) and its overlays (``overlay``)."""
