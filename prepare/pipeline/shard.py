"""shard: the kept segments as HDF5 shards (schema v1), with ``manifest.json`` and ``sequences.csv``.

Segments go to shards in a fixed order (split, video, segment), about ``shard_size_mb`` each. They are
written into a temporary folder which, once complete, becomes the generation that the link ``WORK/shards``
points to (``manifest.publish``): a reader that resolves the folder once never mixes two generations.
"""

from __future__ import annotations

import functools
import itertools
import math
from pathlib import Path

import numpy as np

from .. import executor, manifest, segments, shards
from ..errors import PrepareError
from ..joints import POSE_SIZE
from ..quality import REASONS
from . import Step, extract, index, read_csv, write_csv

VERSION = 2
SEQUENCE_COLUMNS = ["name", "video", "shard", "start", "length", "source_start", "source_end", "actions"]


def _frame_bytes(pose_size: int) -> int:
    return 4 * (pose_size + 3 + 75 + 75) + 8


def plan_shards(selection: list[dict], shard_size_mb: float, pose_size: int) -> list[tuple[str, list[dict]]]:
    """Group segments into shards: [(file name, segments)] in a deterministic order.

    Each split gets as few shards as keep them under about ``shard_size_mb``, of about equal size,
    so that they can be written in parallel in about equal time.
    """
    groups: list[tuple[str, list[dict]]] = []
    ordered = sorted(selection, key=lambda r: (r["split"], r["video"], int(r["segment"])))
    for split, rows in itertools.groupby(ordered, key=lambda r: r["split"]):
        rows = list(rows)
        sizes = [int(r["length"]) * _frame_bytes(pose_size) for r in rows]
        count = max(1, math.ceil(sum(sizes) / (shard_size_mb * 1e6)))
        target, done, shards = sum(sizes) / count, 0.0, []
        for row, size in zip(rows, sizes):
            if not shards or (done >= len(shards) * target and len(shards) < count):
                shards.append((f"{split}-{len(shards):05d}.h5", []))
            shards[-1][1].append(row)
            done += size
        groups += shards
    return groups


def write_shard(extract_dir: Path, checksums: dict, out: Path, classes: list, dataset: str, compression: str,
                pose_size: int, body_model: str, job: tuple[str, list[dict]]) -> dict:
    """Write one planned shard, reading each segment's rows from its video's extract file (checked)."""
    name, rows = job
    path = out / name
    with shards.ShardWriter(path, sum(int(r["length"]) for r in rows), pose_size, classes, dataset=dataset,
                            split=rows[0]["split"], body_model=body_model, compression=compression) as writer:
        for video, pieces in itertools.groupby(rows, key=lambda r: r["video"]):
            with extract.read(extract_dir, video, checksums.get(video)) as f:
                for row in pieces:
                    a, b = int(row["start"]), int(row["end"])
                    data = {k: f[k][a:b] for k in ("pose", "transl", "joints", "keypoints", "betas")}
                    writer.add(shards.Sequence(
                        name=f"{video}_{row['segment']}", video=video, fps=float(row["fps"]),
                        betas=data["betas"].mean(axis=0), pose=data["pose"], transl=data["transl"],
                        joints=data["joints"], keypoints=data["keypoints"],
                        source_frame=np.arange(a, b, dtype=np.int64),
                        actions=[(a.label, a.start, a.end) for a in segments.parse_actions(row["actions"])]))
    return {"file": name, "split": rows[0]["split"], "sha256": manifest.sha256_file(path),
            "bytes": path.stat().st_size, "sequences": len(rows), "frames": sum(int(r["length"]) for r in rows)}


def work(step: Step) -> tuple[dict, dict]:
    ctx, upstream, out, params, fingerprint = step.ctx, step.upstream, step.out, step.params, step.fingerprint
    index_manifest = ctx.upstream("index")
    dataset = index_manifest["dataset"]
    classes = list(index.classes(ctx).items())
    selection = read_csv(ctx.folder("filter") / "selection.csv")
    body_model = index_manifest["layout"]["body_model"]
    pose_size = POSE_SIZE[body_model]
    jobs = plan_shards(selection, params["shard_size_mb"], pose_size)

    partial = step.scratch()
    checksums = {v: found.get("sha256") for v, found in ctx.upstream("extract")["videos"].items()}
    write = functools.partial(write_shard, ctx.folder("extract"), checksums, partial, classes, dataset,
                              params["compression"], pose_size, body_model)
    written = executor.run(write, jobs, ctx.jobs, "shard")
    failed = [w for w in written if isinstance(w, executor.Failure)]
    if failed:
        raise PrepareError(partial, f"writing a shard failed: {failed[0].message}")

    rows = []
    for (file, group), info in zip(jobs, written):
        start = 0
        for row in group:
            rows.append({"name": f"{row['video']}_{row['segment']}", "video": row["video"], "shard": file,
                         "start": start, "length": row["length"], "source_start": row["start"],
                         "source_end": row["end"], "actions": row["actions"]})
            start += int(row["length"])
    write_csv(partial / "sequences.csv", SEQUENCE_COLUMNS, ([r[c] for c in SEQUENCE_COLUMNS] for r in rows))
    counts = upstream["counts"]
    totals = {"videos": counts["videos"], "videos_rejected": counts["videos_rejected"],
              "videos_empty": counts["videos_empty"],
              "frames_in": counts["frames_in"], "frames_kept": counts["frames_kept"],
              "frames_dropped": counts["frames_dropped"], "sequences": len(rows),
              "actions": sum(len(segments.parse_actions(r["actions"])) for r in rows)}
    contents = {"schema": shards.SCHEMA, "schema_version": shards.SCHEMA_VERSION, "dataset": dataset,
                "body_model": body_model, "compression": params["compression"],
                "shards": written, "totals": totals, "classes": [{"code": c, "name": n} for c, n in classes],
                "parameters": {s: ctx.params[s] for s in ("index", "extract", "filter", "shard")},
                "fingerprint": fingerprint}
    manifest.write_json(partial / "manifest.json", contents)
    manifest.publish(partial, out)
    return {"shards": len(written), "sequences": len(rows), "frames": totals["frames_kept"]}, {}


def verify(folder: str | Path) -> list[str]:
    """Problems found re-hashing the shards against ``manifest.json`` and checking schema and accounting."""
    folder = Path(folder).resolve()  # one generation throughout
    try:
        contents = manifest.read_json(folder / "manifest.json")
    except FileNotFoundError:
        return [f"{folder / 'manifest.json'}: not found"]
    problems = []
    listed = {shard["file"] for shard in contents["shards"]}
    problems += [f"{path}: a shard the manifest does not list" for path in sorted(folder.glob("*.h5"))
                 if path.name not in listed]
    frames = sequences = 0
    for shard in contents["shards"]:
        path = folder / shard["file"]
        if not path.exists():
            problems.append(f"{path}: listed in the manifest but missing")
            continue
        if manifest.sha256_file(path) != shard["sha256"]:
            problems.append(f"{path}: sha256 differs from the manifest (the file changed or is damaged)")
            continue
        try:
            with shards.ShardReader(path) as reader:
                n = int(reader.lengths.sum())
                if len(reader) != shard["sequences"] or n != shard["frames"]:
                    problems.append(f"{path}: holds {len(reader)} sequences / {n} frames, "
                                    f"manifest says {shard['sequences']} / {shard['frames']}")
                for field, rows in reader.frame_rows().items():
                    if rows != n:
                        problems.append(f"{path}: frames/{field} has {rows} rows, expected {n}")
                if n and (reader.starts != np.concatenate([[0], np.cumsum(reader.lengths)[:-1]])).any():
                    problems.append(f"{path}: sequences/start does not tile /frames")
        except PrepareError as exc:
            problems.append(str(exc))
            continue
        frames += shard["frames"]
        sequences += shard["sequences"]
    totals = contents["totals"]
    dropped = sum(totals["frames_dropped"].get(r, 0) for r in REASONS)
    if totals["frames_kept"] + dropped != totals["frames_in"]:
        problems.append(f"{folder / 'manifest.json'}: kept {totals['frames_kept']} + dropped {dropped} "
                        f"!= frames in {totals['frames_in']}")
    if not problems and (frames != totals["frames_kept"] or sequences != totals["sequences"]):
        problems.append(f"{folder / 'manifest.json'}: shards hold {frames} frames / {sequences} sequences, "
                        f"totals say {totals['frames_kept']} / {totals['sequences']}")
    return problems
