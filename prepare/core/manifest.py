"""Stage manifests, fingerprints, atomic writes and the CSV cells of every table the tool writes.

Every stage writes its outputs under a temporary name, renames them when complete, and writes its
``_manifest.json`` last: the fingerprint of its inputs and parameters, the resolved parameters, the
stage version and counts. A stage whose stored fingerprint matches does no work.

CSV: a text cell that a spreadsheet would take for a formula (one starting with = + - @, TAB or CR that
is not a number, e.g. a video id ``=1+2``) is written with a leading ``'``, as OWASP advises, and so is
one that starts with ``'``, so that ``csv_rows`` reads every cell back exactly as it was.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import hashlib
import io
import json
import os
import shutil
import tempfile
from pathlib import Path

from .errors import PrepareError

MANIFEST = "_manifest.json"
UMASK = os.umask(0o022)
os.umask(UMASK)


FORMULA = ("=", "+", "-", "@", "\t", "\r")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def csv_cell(value):
    """A value as the tool writes it into a CSV cell: see the module docstring."""
    if isinstance(value, str) and (value.startswith("'") or value.startswith(FORMULA) and not _is_number(value)):
        return "'" + value
    return value


def csv_value(text: str) -> str:
    """A cell read back: the text ``csv_cell`` was given."""
    return text[1:] if text.startswith("'") else text


class csv_writer:
    """``csv.writer`` with ``\n`` line ends whose text cells go through ``csv_cell``; a cell with a CR is
    quoted (``csv`` quotes only the line end's characters, and every reader ends a row at a bare CR)."""

    def __init__(self, file):
        self._file, self._row = file, io.StringIO()
        self._writer = csv.writer(self._row, lineterminator="\r\n")  # so that a cell's CR is quoted

    def writerow(self, row) -> None:
        self._row.seek(0)
        self._row.truncate()
        self._writer.writerow([csv_cell(v) for v in row])
        self._file.write(self._row.getvalue()[:-2] + "\n")

    def writerows(self, rows) -> None:
        for row in rows:
            self.writerow(row)


def csv_rows(file):
    """``csv.DictReader`` of a table the tool wrote, each cell as it was given (``csv_value``)."""
    for row in csv.DictReader(file):
        yield {k: csv_value(v) if isinstance(v, str) else v for k, v in row.items()}


def digest(*parts) -> str:
    """A stable hex digest of JSON-serialisable parts."""
    text = json.dumps(parts, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def file_stamp(path: str | os.PathLike) -> list | None:
    """(size, mtime_ns) of a file, or None if it does not exist: cheap change detection for raw inputs."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return [st.st_size, st.st_mtime_ns]


def folder_stamp(path: str | os.PathLike) -> str | None:
    """A digest of the names, sizes and mtimes of the files in a folder (not recursive)."""
    try:
        folder = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    except (FileNotFoundError, NotADirectoryError):
        return None
    try:
        stamps = []
        for name in sorted(os.listdir(folder)):
            st = os.stat(name, dir_fd=folder, follow_symlinks=False)
            stamps.append(f"{name}\0{st.st_size}\0{st.st_mtime_ns}")
    finally:
        os.close(folder)
    return hashlib.sha1("\n".join(stamps).encode()).hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    """A file's sha256, read through one reused buffer (a shard of tens of MB read in fresh 4 MB blocks took a
    fifth longer: each block is new memory to map)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~UMASK)  # mkstemp makes 0600 files; give outputs the usual permissions
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


class HDF5File:
    """An HDF5 file built in memory, written to ``path`` (atomically, in one plain write) when the block succeeds;
    then ``sha256`` is the written file's digest.

    The HDF5 library never writes to the disk itself: a full disk is an ordinary ``OSError``, not a failed
    write inside the library, after which h5py can crash the process when the file is closed.
    """

    def __init__(self, path: str | os.PathLike, **options):
        self.path, self.options, self.sha256 = path, options, None

    def __enter__(self):
        import h5py

        self._buffer = io.BytesIO()
        self._file = h5py.File(self._buffer, "w", **self.options)
        return self._file

    def __exit__(self, kind, *exc) -> None:
        self._file.close()
        if kind is None:
            self.sha256 = write_bytes(self.path, self._buffer.getbuffer())


def write_bytes(path: str | os.PathLike, data) -> str:
    """Write ``data`` to ``path`` atomically; its sha256."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as out:
            out.write(data)
    return hashlib.sha256(data).hexdigest()


def write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json(path: str | os.PathLike, data) -> None:
    write_text(path, json.dumps(data, indent=2, sort_keys=False, default=str) + "\n")


def read_json(path: str | os.PathLike):
    """A JSON file this tool wrote; a damaged one is one line naming it (a missing one: FileNotFoundError)."""
    with open(path, encoding="utf-8") as f:
        try:
            return json.load(f)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise PrepareError(path, f"damaged: not valid JSON ({exc})") from None
        except RecursionError:  # written by hand or by another tool: this tool nests a few levels
            raise PrepareError(path, "damaged: not valid JSON (nested too deeply)") from None


def read_manifest(folder: str | os.PathLike) -> dict | None:
    try:
        return read_json(Path(folder) / MANIFEST)
    except (FileNotFoundError, PrepareError):  # never completed, or damaged: not complete either way
        return None


def write_manifest(folder: str | os.PathLike, stage: str, version: int, fingerprint: str, params: dict,
                   counts: dict, **extra) -> dict:
    manifest = {"stage": stage, "version": version, "fingerprint": fingerprint, "parameters": params,
                "counts": counts, **extra}
    write_json(Path(folder) / MANIFEST, manifest)
    return manifest


def invalidate(folder: str | os.PathLike) -> None:
    """Remove a stage's manifest first, so an interrupted rewrite is never taken as complete."""
    with contextlib.suppress(FileNotFoundError):
        os.unlink(Path(folder) / MANIFEST)


def lease(folder: Path) -> int | None:
    """A reader's hold on a folder generation: a shared lock on the folder, which ``publish`` never removes
    while any process holds one. Released when the returned descriptor is closed or its process ends;
    None where the file system has no locks."""
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH)
    except OSError:
        os.close(fd)
        return None
    return fd


def _leased(folder: Path) -> bool:
    """Whether a reader holds a lease on the folder."""
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)


def publish(new: Path, link: Path) -> Path:
    """Make the completely written folder ``new`` the generation that ``link`` points to, in one atomic step.

    Generations are ``.<link name>.<n>`` beside the link. A reader that resolved the link once keeps reading
    its generation whole: the previous one stays until the next switch, and any older one while a reader
    holds its ``lease``; the others are removed.
    """
    link = Path(link).absolute()  # generations and the link's target compared as absolute paths
    generations = {int(p.name.rsplit(".", 1)[1]): p for p in link.parent.glob(f".{link.name}.*")
                   if p.name.rsplit(".", 1)[1].isdigit()}
    previous = link.parent / os.readlink(link) if link.is_symlink() else None
    if link.is_dir() and not link.is_symlink():  # a plain folder, as versions before generations wrote it
        number = max(generations, default=0) + 1
        previous = generations[number] = link.parent / f".{link.name}.{number}"
        os.rename(link, previous)
    current = link.parent / f".{link.name}.{max(generations, default=0) + 1}"
    os.rename(new, current)
    pointer = link.parent / f".{link.name}.link.partial"
    pointer.unlink(missing_ok=True)
    os.symlink(current.name, pointer)
    os.replace(pointer, link)
    for old in generations.values():
        if old != previous and not _leased(old):
            shutil.rmtree(old, ignore_errors=True)
    return current
