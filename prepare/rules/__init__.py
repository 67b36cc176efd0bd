"""The preparation's rules, as pure functions: which frames are bad and why (``quality``: tau head sizes,
confidence), motion scores (``scores``), cutting runs into segments and remapping actions (``segments``), the
reasons a frame is dropped, in words and as run rows (``reasons``), and cutting sequences into clips a
text-to-motion loader takes (``clips``)."""
