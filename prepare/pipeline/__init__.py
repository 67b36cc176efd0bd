"""The preparation stages: index -> extract -> filter -> shard -> report, and the one runner they share.

Each stage module gives ``work(step)``, or, when its fingerprint covers more than its upstream stage and
its parameters, ``plan(step, ...)``: those inputs and the work. The runner does the rest, the same way for
every stage: it reads the upstream manifest, skips the work when the stored fingerprint matches and the
stage's outputs are as it wrote them (their sizes and mtimes, kept under ``WORK/.outputs``), says why a
stage is stale when it is not, removes the old manifest before the work starts (so an interrupted
rewrite is never taken as complete) and writes ``_manifest.json`` last, then the outputs' stamps. One
command at a time works in a WORK folder (a lock); leftovers of an interrupted run are swept away before
a stage starts, and a stage that fails leaves none.
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import fcntl
import functools
import importlib
import logging
import os
import shutil
import stat
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..core import executor, manifest, params as settings
from ..outputs import shards as _shards  # noqa: F401: these register the checks of their settings' values
from ..rules import quality as _quality, scores as _scores  # noqa: F401
from ..core.errors import PrepareError
from ..core.layout import load as load_layout

log = logging.getLogger("prepare")


@dataclass(frozen=True)
class Stage:
    """A stage: its name (the command and the settings table), its folder under WORK, its module, its upstream."""

    name: str
    folder: str
    module: str
    upstream: str | None

    def load(self):
        return importlib.import_module(f"{__name__}.{self.module}")


STAGES = (Stage("index", "index", "index", None), Stage("extract", "extract", "extract", "index"),
          Stage("filter", "filter", "selection", "extract"), Stage("shard", "shards", "shard", "filter"),
          Stage("report", "reports", "report", "shard"))
BY_NAME = {s.name: s for s in STAGES}


def parameters(overrides: tuple[str, ...] | list[str] = (), config=None, work: Path | None = None) -> dict[str, dict]:
    """Every stage's resolved parameters (stage files, the settings ``work`` keeps, a run's config file, --set),
    checked before any stage runs."""
    staged(overrides)
    return settings.load(tuple(BY_NAME), overrides, config, work)


def staged(overrides: tuple[str, ...] | list[str] = ()) -> None:
    """A --set that names no stage (``tau=1.5``) is refused, with the settings that end in its name
    (``filter.tau``), or else the closest ones."""
    for text in overrides:
        key = settings.split(text)[0]
        if "." in key:
            continue
        names = [f"{stage}.{k}" for stage, values in settings.defaults(tuple(BY_NAME)).items() for k in values
                 if k != "version"]
        bare = {name.rpartition(".")[2] for name in names}
        close = [n for n in names if n.endswith(f".{key}")] or \
            [n for n in names if n.rpartition(".")[2] in difflib.get_close_matches(key, bare, n=3, cutoff=0.6)]
        raise settings.SettingError(f"{key}: unknown stage {key!r} (a setting is STAGE.KEY"
                                    + (f"); did you mean {' or '.join(close)}?" if close else
                                       f"; stages: {', '.join(BY_NAME)})"))


def same_dataset(layout: dict | None, held: str, asked: str) -> bool:
    """Whether a WORK that holds the dataset ``held`` (indexed with ``layout``, as its index recorded it) is run as
    ``asked``: the same name, or the same layout under another name (``sample`` extends ``charades`` and changes
    nothing of it). A layout that extends another and changes where or how it reads its inputs (``wham``, whose
    fits are WHAM's) is another dataset."""
    if held == asked:
        return True
    try:
        wanted = load_layout(asked).as_dict()
    except PrepareError:
        return False
    return isinstance(layout, dict) and {k: v for k, v in layout.items() if k != "name"} == \
        {k: v for k, v in wanted.items() if k != "name"}


def recorded(work: str | os.PathLike, dataset: str | None = None,
             raw: str | os.PathLike | None = None) -> tuple[str | None, str | None, list[str]]:
    """The dataset and RAW a command in WORK runs with: those given, else those WORK's index recorded (None
    where neither is known); and the lines to say: which were taken from the record, and a warning when a
    given RAW is not the recorded one (the index then reads it again)."""
    where = Path(work) / BY_NAME["index"].folder
    try:
        held = manifest.read_manifest(where) or {}
    except OSError:  # no folder there to read (WORK or its index is a file): the stage says so when it runs
        held = {}
    taken = [f"--{name} {_shown(value)}" for name, value, given in
             (("dataset", held.get("dataset"), dataset), ("raw", held.get("raw"), raw)) if given is None and value]
    said = [f"using {' '.join(taken)}, as {where} recorded"] if taken else []
    if raw is not None and held.get("raw") and Path(raw).resolve() != Path(held["raw"]):
        said.append(f"warning: --raw {raw} is not the RAW that {where} recorded ({_shown(held['raw'])}): the index "
                    f"reads {raw} again")
    return dataset or held.get("dataset"), raw if raw is not None else held.get("raw"), said


def _shown(path: str) -> str:
    """A recorded absolute path as a message shows it: relative to the current folder when it lies inside it."""
    try:
        return str(Path(path).relative_to(Path.cwd())) if Path(path).is_absolute() else str(path)
    except ValueError:
        return str(path)


@dataclass
class Context:
    """What every stage needs: the work folder, resolved parameters and how to run."""

    work: Path
    params: dict[str, dict]
    jobs: int = 1
    force: bool = False
    body_models: str | None = None
    say: Callable[[str], None] = field(default=lambda message: log.info(message))
    scheduler: str | None = None  # where per-video work runs: None (a process pool), "local" or a Dask address
    backend: executor.Backend | None = None  # the pool or cluster that runs it (None: each stage starts a pool)
    handoff: dict | None = None  # what a stage hands the next within one `prepare run` (None: nothing is handed)

    def run(self, fn: Callable, items, label: str, here: bool = False) -> list:
        """``[fn(item) ...]`` on this run's backend, in ``jobs`` processes (``executor.run``)."""
        return executor.run(fn, items, self.jobs, label, here=here, on=self.backend)

    def imap(self, fn: Callable, items, label: str):
        """``fn(item)`` for each item, as each is ready, on this run's backend (``executor.imap``)."""
        return executor.imap(fn, items, self.jobs, label, on=self.backend)

    def shared_folders(self, raw: str | os.PathLike | None = None) -> list[Path]:
        """The folders every worker must see: WORK, and RAW (given, or the one the index stage recorded)."""
        found = manifest.read_manifest(self.folder("index")) if raw is None else None
        raw = raw if raw is not None else (found or {}).get("raw")
        return [Path(self.work).resolve(), *([Path(raw).resolve()] if raw else [])]

    def folder(self, stage: str) -> Path:
        """The folder a stage writes, by the stage's name."""
        return self.work / BY_NAME[stage].folder

    def upstream(self, stage: str) -> dict:
        """The manifest of a completed earlier stage, or a clear error."""
        found = manifest.read_manifest(self.folder(stage))
        if found is None:
            raise PrepareError(self.folder(stage), f"the {stage} stage has not completed; run `prepare {stage}` first")
        return found


@dataclass
class Step:
    """One run of a stage, as the runner resolved it."""

    ctx: Context
    params: dict  # the stage's resolved parameters
    out: Path  # the stage's folder
    upstream: dict | None  # the upstream stage's manifest
    fingerprint: str = ""  # set before the work starts
    scratches: list[Path] = field(default_factory=list)

    def scratch(self) -> Path:
        """A new empty folder in WORK for outputs swapped into place when complete (removed if not)."""
        path = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.", suffix=".partial", dir=self.ctx.work))
        path.chmod(0o777 & ~manifest.UMASK)  # mkdtemp makes 0700 folders; outputs get the usual permissions
        self.scratches.append(path)
        return path


@dataclass
class Plan:
    """A stage's own fingerprint inputs (beside its name, version, parameters and upstream) and its work.

    ``work()`` writes the stage folder and returns (counts, other manifest fields).
    """

    inputs: list
    work: Callable[[], tuple[dict, dict]]


@dataclass
class StageResult:
    stage: str
    skipped: bool
    manifest: dict
    notes: list[str] = field(default_factory=list)  # what a user should know: problems and where to read them


_HELD: dict[Path, int] = {}
_LOCKS: set[int] = set()  # the descriptors that hold them


def _not_inherited() -> None:
    """In a forked worker: close its copies of the parent's lock descriptors. A worker that outlives the
    block holding a lock (a pool kept for a command) must not keep WORK locked; closing a copy leaves the
    parent's lock in place."""
    for fd in _LOCKS:
        os.close(fd)
    _LOCKS.clear()
    _HELD.clear()


os.register_at_fork(after_in_child=_not_inherited)


@contextlib.contextmanager
def locked(work: Path):
    """Hold WORK for this process (re-entrant); a second command on the same WORK is refused."""
    work = Path(work).resolve()
    if work in _HELD:
        _HELD[work] += 1
        try:
            yield
        finally:
            _HELD[work] -= 1
        return
    work.mkdir(parents=True, exist_ok=True)
    fd = os.open(work / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise PrepareError(work, "another prepare command is working in this folder; wait for it to end") from None
        _HELD[work] = 1
        _LOCKS.add(fd)
        try:
            yield
        finally:
            del _HELD[work]
            _LOCKS.discard(fd)
    finally:
        os.close(fd)


def _sweep(work: Path, out: Path) -> None:
    """Remove what an interrupted run left: scratch folders in WORK, temporary files in the stage folder."""
    for leftover in [*work.glob(f".{out.name}.*.partial"), *(out.glob(".*.partial") if out.is_dir() else [])]:
        if leftover.is_dir():
            shutil.rmtree(leftover, ignore_errors=True)
        else:
            leftover.unlink(missing_ok=True)


class StageInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped a stage: nothing of its unfinished work was recorded, and a rerun resumes."""

    def __init__(self, stage: str):
        super().__init__(stage)
        self.stage = stage

    def __str__(self) -> str:
        return f"interrupted in {self.stage}; rerun to resume"


def run(ctx: Context, name: str, *args) -> StageResult:
    """Run one stage unless it is up to date; Ctrl-C raises ``StageInterrupted`` naming it."""
    with locked(ctx.work):
        try:
            return _run(ctx, name, *args)
        except StageInterrupted:
            raise
        except KeyboardInterrupt:
            raise StageInterrupted(name) from None


@dataclass
class Judged:
    """A stage before it runs: its step, the work it would do, its stored manifest, and why it would run
    (``reason``; None when it is up to date)."""

    module: object
    step: Step
    plan: Plan
    found: dict | None
    reason: str | None


def judge(ctx: Context, name: str, *args) -> Judged:
    """Whether a stage is up to date, from its inputs' fingerprint, its settings and its recorded outputs,
    without doing its work; ``args``: index's dataset and RAW."""
    stage = BY_NAME[name]
    module = stage.load()
    upstream = ctx.upstream(stage.upstream) if stage.upstream else None
    step = Step(ctx, ctx.params[name], ctx.folder(name), upstream)
    held = manifest.read_manifest(step.out) if name == "index" and args else None
    if held is not None and held.get("dataset") is not None and not same_dataset(held.get("layout"), held["dataset"],
                                                                                  args[0]):
        raise PrepareError(ctx.work, f"holds the {held['dataset']} dataset, not {args[0]}: give another --work "
                                     f"(one WORK folder per dataset run)")
    plan = module.plan(step, *args) if hasattr(module, "plan") else Plan([], functools.partial(module.work, step))
    step.fingerprint = manifest.digest(name, module.VERSION, step.params, upstream and upstream["fingerprint"],
                                       *plan.inputs)
    found = manifest.read_manifest(step.out)
    current = found is not None and found.get("fingerprint") == step.fingerprint
    changed = outputs_changed(ctx.work, name, found["fingerprint"], step.out) if current else None
    reason = ("--force" if ctx.force else changed) if current else stale_because(found, module.VERSION, step.params)
    return Judged(module, step, plan, found, reason)


def status(ctx: Context, dataset: str, raw: str | os.PathLike) -> list[tuple[str, str | None]]:
    """For each stage in order, why `prepare run` would redo it (None: up to date); once a stage would run,
    every later one would too, as its upstream changes."""
    found: list[tuple[str, str | None]] = []
    for stage in STAGES:
        earlier = next((name for name, reason in found if reason), None)
        if earlier:
            found.append((stage.name, f"{earlier} runs before it"))
        else:
            found.append((stage.name, judge(ctx, stage.name, *((dataset, raw) if stage.name == "index" else ())).reason))
    return found


def _run(ctx: Context, name: str, *args) -> StageResult:
    judged = judge(ctx, name, *args)
    module, step, plan, found = judged.module, judged.step, judged.plan, judged.found
    if judged.reason is None:
        return StageResult(name, True, found, _notes(module, ctx, found))
    log.info("%s: %s", name, judged.reason)
    _sweep(ctx.work, step.out)
    manifest.invalidate(step.out)
    try:
        counts, extra = plan.work()
    finally:
        for scratch in step.scratches:  # swapped into place when the work succeeded; else not wanted
            shutil.rmtree(scratch, ignore_errors=True)
    written = manifest.write_manifest(step.out, name, module.VERSION, step.fingerprint, step.params, counts,
                                      upstream=step.upstream and step.upstream["fingerprint"], **extra)
    manifest.write_json(_stamps(ctx.work, name), {"fingerprint": step.fingerprint, "outputs": outputs(step.out)})
    return StageResult(name, False, written, _notes(module, ctx, written))


def _notes(module, ctx: Context, found: dict) -> list[str]:
    return module.notes(ctx, found) if hasattr(module, "notes") else []


def _stamps(work: Path, stage: str) -> Path:
    """Where the stamps of a stage's outputs are kept: beside the stage folders, so that those stay the same
    bytes whenever they are made again."""
    return work / ".outputs" / f"{stage}.json"


def outputs(folder: Path) -> dict[str, list]:
    """The stamp (size, mtime) of every file a stage wrote in its folder, by its path there (not the manifest), in
    the order of the paths' parts. One ``stat`` a file: a report's folder holds hundreds."""
    folder, found = folder.resolve(), {}
    for top, _, names in os.walk(folder):
        where = os.path.relpath(top, folder)
        for name in names:
            if name == manifest.MANIFEST or name.endswith(".partial"):
                continue
            try:
                st = os.stat(os.path.join(top, name))
            except FileNotFoundError:  # a link to nothing
                continue
            if stat.S_ISREG(st.st_mode):
                found[name if where == "." else f"{where}/{name}"] = [st.st_size, st.st_mtime_ns]
    return dict(sorted(found.items(), key=lambda item: item[0].split("/")))


def outputs_changed(work: Path, stage: str, fingerprint: str, folder: Path, shown: int = 3) -> str | None:
    """Why the outputs the stage recorded with ``fingerprint`` are no longer what it wrote (missing, or another
    size or mtime), or None. Files added beside them are not its outputs; none recorded: not checked."""
    try:
        recorded = manifest.read_json(_stamps(work, stage))
    except (FileNotFoundError, PrepareError):
        return None
    if recorded.get("fingerprint") != fingerprint:
        return None
    now = outputs(folder) if folder.is_dir() else {}
    differ = [f"{name} {'missing' if name not in now else 'changed'}" for name, stamp in recorded["outputs"].items()
              if now.get(name) != stamp]
    if not differ:
        return None
    more = f" and {len(differ) - shown} more" if len(differ) > shown else ""
    return f"its outputs changed since it wrote them: {', '.join(differ[:shown])}{more}"


def out_of_date(work: str | os.PathLike, until: str = STAGES[-1].name, stopped: str | None = None) -> str | None:
    """One line when a stage's outputs (up to ``until``) no longer follow its upstream stage's, naming the first
    such stage, why (an earlier stage was run alone since, or ``stopped``: the run that just ended stopped
    after that stage, before this one) and the command that brings WORK up to date."""
    work = Path(work)
    names = [s.name for s in STAGES]
    for stage in STAGES[1:names.index(until) + 1]:
        mine = manifest.read_manifest(work / stage.folder)
        before = manifest.read_manifest(work / BY_NAME[stage.upstream].folder)
        if mine is not None and (before is None or mine.get("upstream") != before["fingerprint"]):
            later = ", ".join(f"`prepare {s.name}`" for s in STAGES[STAGES.index(stage):])
            if stopped is not None and names.index(stage.name) > names.index(stopped):
                return (f"{work / stage.folder} is out of date: this run stopped after {stopped}; `prepare run` "
                        f"without --until or --no-report (or {later}) brings it up to date")
            return (f"{work / stage.folder} is out of date: `prepare {stage.upstream}` ran after it; "
                    f"run `prepare run` (or {later}) to bring it up to date")
    return None


def edited(work: str | os.PathLike) -> str | None:
    """One line when a stage's outputs are not what it wrote (a table edited by hand), as ``status`` says it,
    naming the first such stage; or None."""
    work = Path(work)
    for stage in STAGES:
        mine = manifest.read_manifest(work / stage.folder)
        changed = mine and outputs_changed(work, stage.name, mine.get("fingerprint"), work / stage.folder)
        if changed:
            return (f"{work / stage.folder}: {changed}; what is shown reads them as they are now (`prepare run` "
                    f"makes them again)")
    return None


def stale_because(found: dict | None, version: int, params: dict) -> str:
    """Why a stage's stored manifest no longer matches: the parameters or version that changed, else its inputs."""
    if found is None:
        return "no complete earlier run"
    if found.get("version") != version:
        return f"stage version {found.get('version')} -> {version}"
    before = found.get("parameters", {})
    changed = [f"{k} {before.get(k)!r} -> {params.get(k)!r}" for k in sorted(set(before) | set(params))
               if before.get(k) != params.get(k)]
    return f"parameters changed: {', '.join(changed)}" if changed else "its inputs changed"


def run_all(ctx: Context, dataset: str, raw: str | os.PathLike, until: str = STAGES[-1].name) -> list[StageResult]:
    """Every stage in order up to ``until``, each saying what it did, on one backend for all: ``ctx.backend``,
    or one opened for the run (``ctx.scheduler``); extract hands the filter what it judged (``ctx.handoff``)."""
    ctx = dataclasses.replace(ctx, handoff={})
    with locked(ctx.work), contextlib.ExitStack() as stack:
        if ctx.backend is None:
            shared = ctx.shared_folders(raw) if ctx.scheduler else ()
            ctx = dataclasses.replace(ctx, backend=stack.enter_context(executor.backend(ctx.scheduler, ctx.jobs,
                                                                                         shared)))
        return _run_all(ctx, dataset, raw, until)


def _run_all(ctx: Context, dataset: str, raw: str | os.PathLike, until: str) -> list[StageResult]:
    """The stages in order; Ctrl-C between two of them (saying what one did) names the stage at hand."""
    results = []
    for stage in STAGES[:[s.name for s in STAGES].index(until) + 1]:
        try:
            started = time.perf_counter()
            result = run(ctx, stage.name, dataset, raw) if stage.name == "index" else run(ctx, stage.name)
            counts = ", ".join(f"{k} {v}" for k, v in result.manifest.get("counts", {}).items() if isinstance(v, int))
            ctx.say(f"{stage.name:8s} {'up to date' if result.skipped else 'done'} "
                    f"({time.perf_counter() - started:.2f} s) {counts}")
            for note in result.notes:
                ctx.say(f"         {note}")
        except StageInterrupted:
            raise
        except KeyboardInterrupt:
            raise StageInterrupted(stage.name) from None
        results.append(result)
    return results


def plural(count: int, noun: str) -> str:
    """``1 video``, ``2 videos``."""
    return f"{count} {noun}{'' if count == 1 else 's'}"


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(manifest.csv_rows(f))


def write_csv(path: Path, columns: list[str], rows) -> None:
    with manifest.atomic_path(path) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            writer = manifest.csv_writer(f)
            writer.writerow(columns)
            writer.writerows(rows)
