"""The sample datasets' outputs, byte for byte, against digests recorded from an earlier release.

Restructuring must not change a byte of what users read. What legitimately differs between two
runs is left out: the fingerprints (they cover raw files' mtimes), the RAW and WORK paths, and the
sha256 and stamp (size, mtime) of each extract file in extract's manifest (the file holds its fingerprint). Regenerate after a
deliberate change with ``python tests/test_golden.py RAW_CHARADES WORK_CHARADES RAW_PROX WORK_PROX``.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

import h5py
import pytest

GOLDEN = Path(__file__).parent / "data" / "golden_outputs.json"
VOLATILE_KEYS = {"fingerprint", "upstream", "raw", "index"}


def _scrub(value):
    if isinstance(value, dict):
        return {k: _scrub(v) for k, v in value.items() if k not in VOLATILE_KEYS}
    if isinstance(value, list):
        return [_scrub(v) for v in value]
    return value


def _text(path: Path, raw: Path, work: Path) -> bytes:
    text = path.read_text(encoding="utf-8").replace(os.fspath(raw), "RAW").replace(os.fspath(work), "WORK")
    if path.name == "videos.csv" and path.parent.name == "index":  # last column: per-video raw fingerprint
        text = re.sub(r",[0-9a-f]{20}$", ",", text, flags=re.M)
    if path.suffix == ".json":
        data = _scrub(json.loads(text))
        for video in data.get("videos", {}).values() if path.parent.name == "extract" else ():
            video.pop("sha256", None)
            video.pop("stamp", None)
        text = json.dumps(data, sort_keys=True)
    return text.encode()


def _h5(path: Path, raw: Path) -> bytes:
    """An extract file's datasets and attributes, without its fingerprint attribute, RAW as a name."""
    h = hashlib.sha256()
    with h5py.File(path, "r") as f:
        for name in sorted(f):
            value = f[name][()]
            h.update(name.encode() + (repr(value.tolist()).encode() if value.dtype == object else value.tobytes()))
        for name in sorted(set(f.attrs) - {"fingerprint"}):
            h.update(name.encode() + repr(f.attrs[name]).replace(os.fspath(raw), "RAW").encode())
    return h.digest()


def digests(work: Path, raw: Path) -> dict[str, str]:
    """Per output file; ``shards`` is a link to its generation, and hidden names (generations, the lock) are not read."""
    out = {}
    stages = sorted(p for p in work.iterdir() if not p.name.startswith(".") and p.name != "reports")
    for path in sorted(path for stage in stages for path in [stage, *stage.rglob("*")]):
        rel = path.relative_to(work)
        if not path.is_file():
            continue
        if rel.parts[0] == "shards" and path.suffix == ".h5":
            data = path.read_bytes()  # shards are deterministic bytes: compared whole
        elif path.suffix == ".h5":
            data = _h5(path, raw.resolve())
        else:
            data = _text(path, raw.resolve(), work)
        out[rel.as_posix()] = hashlib.sha256(data).hexdigest()
    return out


@pytest.mark.parametrize("dataset", ["charades", "prox"])
def test_outputs_are_byte_identical_to_the_recorded_release(dataset, request):
    work = request.getfixturevalue(f"{dataset}_work")
    raw = request.getfixturevalue(f"{dataset}_raw")
    expected = json.loads(GOLDEN.read_text())[dataset]
    found = digests(work, raw)
    assert sorted(found) == sorted(expected)
    changed = [name for name in expected if found[name] != expected[name]]
    assert not changed, f"outputs differ from the recorded release: {changed}"


if __name__ == "__main__":  # record a deliberate change; the work folders are fresh runs of the samples, jobs 1 and 2
    import sys

    raw_c, work_c, raw_p, work_p = map(Path, sys.argv[1:5])
    GOLDEN.write_text(json.dumps({"charades": digests(work_c, raw_c), "prox": digests(work_p, raw_p)}, indent=1,
                                 sort_keys=True) + "\n")
