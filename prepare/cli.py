"""The command line: one thin command per stage over the library.

Exit codes: 0 success; 1 a domain error (one line naming the file and the problem); 2 bad usage; 3 `status
--exit-code`: `prepare run` would redo a stage; 130 Ctrl-C (one line, at any moment: as a shell reports SIGINT);
141 the output's reader stopped reading (`| head`): nothing is said, as a shell reports SIGPIPE.
"""

from __future__ import annotations

from .core import interrupts

_LOADING = interrupts.hold_while_loading()  # what follows loads with Ctrl-C held (until the end of the module)

import contextlib
import dataclasses
import functools
import json
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import click

from . import __version__
from .core.errors import PrepareError, WorkError
from .core.layout import DATASETS
from .core.params import SettingError, split as split_setting, trainer_config
from .pipeline import BY_NAME as STAGE_BY_NAME, StageInterrupted


class BadSetting(click.ClickException):
    """A bad setting is bad usage: one line, exit 2."""

    exit_code = 2


def _bad_setting(exc: SettingError):
    raise BadSetting(f"--set {exc}") from None


PENDING = 3  # `status --exit-code`: `prepare run` would redo a stage (1 and 2 keep their meanings)
BROKEN_PIPE = 141  # the reader of the output stopped reading (`| head`): 128 + SIGPIPE, as a shell reports it


def _domain_errors(fn):
    """Library errors become one-line messages with exit status 1; a bad setting is bad usage (exit 2);
    Ctrl-C is one line with exit status 130."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            with interrupts.interruptible():
                return fn(*args, **kwargs)
        except PrepareError as exc:
            raise click.ClickException(str(exc)) from None
        except WorkError as exc:  # not the input's fault: nothing was recorded, a rerun redoes the work
            logging.getLogger("prepare").info("%s", exc.details.rstrip())
            raise click.ClickException(f"{exc} (nothing was recorded; rerun to redo it, -v for the traceback)") from None
        except SettingError as exc:
            _bad_setting(exc)
        except StageInterrupted as exc:  # Ctrl-C: as a shell reports SIGINT
            click.echo(str(exc), err=True)
            raise click.exceptions.Exit(130) from None
        except interrupts.NotBegun:  # held while the options were read
            click.echo(interrupts.NOT_BEGUN, err=True)
            raise click.exceptions.Exit(interrupts.STATUS) from None
        except KeyboardInterrupt:  # outside a stage: before the stages began, after they ended, another command
            click.echo(interrupts.INTERRUPTED, err=True)
            raise click.exceptions.Exit(interrupts.STATUS) from None
        except BrokenPipeError:  # the reader of stdout stopped (`| head`): quietly, as a shell reports SIGPIPE
            sys.stdout = click.utils.PacifyFlushWrapper(sys.stdout)  # nothing left to flush at exit
            raise click.exceptions.Exit(BROKEN_PIPE) from None
        except OSError as exc:  # a read-only or full WORK, a folder that cannot be read: the environment
            where = f"{exc.filename}: " if exc.filename else ""
            raise click.ClickException(f"{where}{exc.strerror or exc}") from None
    return wrapper


def _context(how: StageOptions, body_models=None, raw=None, stage=None, keep=True):
    """The run's context; ``stage``: a single-stage command, which refuses a --set of another stage (that
    stage's outputs are read as they were made, so the setting would apply nowhere). The settings start from
    those WORK keeps (``WORK/params.toml``), and are kept there when ``keep``: saying which changed."""
    from .core.executor import backend, default_jobs
    from .core.params import KEPT, keep as keep_settings
    from .pipeline import Context, locked, parameters
    work, overrides, scheduler = how.work, how.overrides, how.scheduler
    params = parameters(overrides, how.config, work)  # every value checked first
    for text in overrides if stage else ():
        other = split_setting(text)[0].partition(".")[0]
        if other != stage:
            raise SettingError(f"{text}: `prepare {stage}` runs the {stage} stage alone, on {other}'s outputs as they "
                               f"were made; change it with `prepare {other} --set` or `prepare run --set`")
    from .pipeline.recipe import raised_by_work
    if (raised := raised_by_work(work, params, overrides)) is not None:
        click.echo(f"warning: {raised}", err=True)
    if keep:  # nothing is written before WORK is held: a refused command leaves params.toml as it was
        click.get_current_context().with_resource(locked(Path(work)))
    changed = keep_settings(Path(work), params) if keep else []
    if changed:
        click.echo(f"{Path(work) / KEPT}: {', '.join(changed)} (kept: the next runs in this WORK start from it)",
                   err=True)
    if scheduler:  # workers elsewhere resolve paths against their own folder: give them absolute ones
        work, body_models = Path(work).resolve(), body_models and os.path.abspath(body_models)
    ctx = Context(Path(work), params, how.jobs or default_jobs(), how.force, body_models,
                  say=_say, scheduler=scheduler)
    # the command's per-video work runs on Dask, or on one process pool, until it ends
    shared = ctx.shared_folders(raw) if scheduler else ()
    ctx.backend = click.get_current_context().with_resource(backend(scheduler, ctx.jobs, shared))
    return ctx


work_option = click.option("--work", required=True, type=click.Path(file_okay=False, path_type=Path),
                           help="The work folder of this dataset run (stage outputs go under it).")
set_option = click.option("--set", "overrides", multiple=True, metavar="STAGE.KEY=VALUE",
                          help="Override a stage parameter, e.g. --set filter.tau=1.5 (repeatable).")
jobs_option = click.option("--jobs", type=click.IntRange(min=1), default=None,
                           help="Worker processes for per-video work [default: the number of cores].")
scheduler_option = click.option(
    "--scheduler", default=None, metavar="local|ADDRESS",
    help="Run per-video work on Dask distributed: `local` starts a cluster of --jobs worker processes here, "
         "tcp://HOST:8786 uses a running cluster's scheduler (its workers need this package installed). WORK and "
         "RAW must be on a file system every worker mounts at the same paths; that is checked at start. Needs "
         "`pip install 'prepare[dask]'` [default: a process pool on this machine].")
force_option = click.option("--force", is_flag=True, help="Redo the work even if its fingerprint matches.")
body_option = click.option("--body-models", type=click.Path(file_okay=False), default=None,
                           help="Folder of SMPL/SMPL-X model files (or set PREPARE_BODY_MODELS).")
dataset_option = click.option("--dataset", required=True, type=click.Choice(DATASETS),
                              help="Which raw layout (manifests/<dataset>.toml).")
raw_option = click.option("--raw", required=True, type=click.Path(exists=True, file_okay=False),
                          help="The raw dataset folder.")
recorded_dataset_option = click.option("--dataset", type=click.Choice(DATASETS), default=None,
                                       help="Which raw layout (manifests/<dataset>.toml) [default: the one WORK/index "
                                            "recorded].")
recorded_raw_option = click.option("--raw", type=click.Path(exists=True, file_okay=False), default=None,
                                   help="The raw dataset folder [default: the one WORK/index recorded].")


def _recorded(work: Path, dataset: str | None, raw: str | None, missing: str = "") -> tuple[str, str]:
    """The dataset and RAW to run with, those WORK's index recorded where not given (saying so); a usage error
    when neither gives one."""
    from .pipeline import recorded
    dataset, raw, said = recorded(work, dataset, raw)
    if dataset is None or raw is None:
        name = "--dataset" if dataset is None else "--raw"
        raise click.UsageError(f"Missing option '{name}' ({work} has no complete index that records it{missing}).")
    for line in said:
        _say(line, always=line.startswith("warning:"))
    return dataset, raw


def _device(ctx, param, value):
    from .rtvae.train import pick_device
    try:
        return pick_device(value)
    except PrepareError as exc:
        raise click.BadParameter(exc.problem.removeprefix("--device "), ctx=ctx, param_hint="--device") from None


def _trainer_settings(ctx, param, value):
    """The trainer's --set, checked first (an eager option): a bad one is refused before torch loads."""
    from .core.params import load_trainer
    try:
        load_trainer(list(value))
    except SettingError as exc:
        _bad_setting(exc)
    return value


def _trainer_config(ctx, param, value):
    """A trainer --config, checked first (an eager option): a bad value is the file's error (exit 1)."""
    try:
        trainer_config(value)
    except PrepareError as exc:
        raise click.ClickException(str(exc)) from None
    return value


_DEVICE = {"type": click.Choice(["auto", "cpu", "cuda"]), "default": "auto", "show_default": True,
           "help": "auto: cuda when a CUDA device is available, else cpu."}
device_option = click.option("--device", callback=_device, **_DEVICE)
unchecked_device_option = click.option("--device", **_DEVICE)  # resolved by the command, after its checks
def shards_option(help: str = "A shards folder (with manifest.json), e.g. WORK/shards."):
    return click.option("--shards", required=True, type=click.Path(exists=True, file_okay=False, path_type=Path),
                        help=help)
config_option = click.option("--config", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
                              help="A TOML file of stage settings, one table per stage ([filter] tau = 1.5); "
                                   "--set wins over it. `prepare params` shows what is resolved.")


def grouped(name: str, make, *options):
    """Click ``options`` handed to the command as one value, ``make(**their values)``, under ``name``."""
    def probe():
        pass
    for option in options:
        option(probe)
    keys = {p.name for p in probe.__click_params__}

    def decorate(fn):
        @functools.wraps(fn)
        def command(**values):
            mine = {k: values.pop(k) for k in keys}
            return fn(**values, **{name: make(**mine)})
        for option in reversed(options):  # listed in --help in the order given
            command = option(command)
        return command
    return decorate


def _start(resume: bool, force: bool) -> str:
    """How a training starts (``train``'s ``start``): --resume, --force, or neither."""
    if resume and force:
        raise click.UsageError("--resume continues the run in OUT and --force starts it again: give one")
    return "resume" if resume else "again" if force else "new"


@dataclass(frozen=True)
class StageOptions:
    """What every stage command is told: its WORK, the settings (--config, then each --set), how to run the
    per-video work (--jobs, --scheduler) and whether to redo it (--force)."""

    work: Path
    config: Path | dict | None  # a file, or the tables a recipe gives
    overrides: tuple[str, ...]
    jobs: int | None
    scheduler: str | None
    force: bool

    def __post_init__(self):
        if self.scheduler not in (None, "local") and self.jobs is not None:
            raise click.UsageError(f"--jobs {self.jobs}: a running cluster ({self.scheduler}) has its own workers; "
                                   "--jobs sets how many work here, or with --scheduler local")


@dataclass(frozen=True)
class Output:
    """Where `generate` writes: the motion (a file, or a folder of meshes) in a format, a preview animation,
    and the body models a mesh or the joints need."""

    out: Path
    fmt: str | None
    preview: Path | None
    body_models: str | None


stage_options = grouped("how", StageOptions, work_option, config_option, set_option, jobs_option, scheduler_option,
                        force_option)


SECTIONS = (("Prepare a dataset (in pipeline order)", ("sample", "index", "extract", "filter", "shard", "report", "run")),
            ("Look at and share what was prepared", ("inspect", "verify", "params", "recipe", "diff", "export")),
            ("Train and evaluate", ("train", "generate", "train-recognizer", "evaluate", "paper")))


class Commands(click.Group):
    """The commands in pipeline order, in sections, each with its whole first line of help."""

    def main(self, *args, **kwargs):
        """Run a command. Ctrl-C stops its work (``interrupts.interruptible``); while it cannot stop cleanly (its
        options are read, its workers stopped, its work folder released) Ctrl-C is held, then ends it: one line,
        exit 130."""
        with interrupts.holding() as came:
            code = None
            try:
                return super().main(*args, **kwargs)
            except SystemExit as exc:
                code = exc.code
                raise
            finally:
                if came() and code != interrupts.STATUS:  # not said yet
                    click.echo(interrupts.INTERRUPTED, err=True)
                    raise SystemExit(interrupts.STATUS)

    def invoke(self, ctx):
        """The command; under its --json, an error (its options' too) is also the one JSON object on stdout,
        ``{"error": "..."}``, so that a script reading stdout learns why there is nothing else."""
        given = list(ctx.args)  # the command's own arguments (its name aside)
        try:
            return super().invoke(ctx)
        except click.ClickException as exc:
            command = self.commands.get(ctx.invoked_subcommand or "")
            if "--json" in given and command is not None and any(p.name == "as_json" for p in command.params):
                click.echo(json.dumps({"error": exc.format_message()}, ensure_ascii=False))
            raise

    def list_commands(self, ctx):
        listed = [name for _, names in SECTIONS for name in names if name in self.commands]
        return listed + sorted(set(self.commands) - set(listed))

    def format_commands(self, ctx, formatter):
        listed = self.list_commands(ctx)
        sections = [*SECTIONS, ("Other", tuple(n for n in listed if not any(n in names for _, names in SECTIONS)))]
        for title, names in sections:
            rows = [(n, self.commands[n].get_short_help_str(limit=200)) for n in names if n in self.commands]
            if rows:
                with formatter.section(title):
                    formatter.write_dl(rows)


HELP_VERBOSE = "Say why each stage is redone, and log warnings about individual files."
HELP_QUIET = "No progress bars or progress lines: only warnings, errors and where the results are."


_RUN_LOGS: list[logging.Handler] = []  # the run logs being written (`prepare run`)


def _say(message: str, always: bool = False) -> None:
    """A progress line, on stderr (none with -q unless ``always``), and in the run log."""
    from .core.executor import quiet
    if always or not quiet():
        click.echo(message, err=True)
    for handler in _RUN_LOGS:
        handler.emit(logging.makeLogRecord({"msg": message, "levelno": logging.INFO, "levelname": "INFO"}))


@contextlib.contextmanager
def _run_log(work: Path):
    """WORK/logs/run-<UTC time>.log, whatever -v and -q show: the command, each stage's lines, why a stage
    ran (the -v lines), warnings, and how the run ended (with a worker's traceback)."""
    from datetime import datetime, timezone
    folder = Path(work) / "logs"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"run-{datetime.now(timezone.utc).strftime('%Y%m%d-%H%M%S-%f')}.log"
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    root = logging.getLogger()
    level, consoles = root.level, {console: console.level for console in root.handlers}
    for console in consoles:  # the terminal keeps showing what it did
        console.setLevel(max(console.level, level))
    root.setLevel(min(level, logging.INFO))
    root.addHandler(handler)
    _RUN_LOGS.append(handler)
    handler.emit(logging.makeLogRecord({"msg": "prepare " + " ".join(sys.argv[1:]), "levelno": logging.INFO,
                                        "levelname": "INFO"}))
    try:
        yield path
    except BaseException as exc:
        ended = "interrupted" if isinstance(exc, (KeyboardInterrupt, StageInterrupted)) else \
            f"stopped: {type(exc).__name__}: {(str(exc).strip().splitlines() or [''])[0]}"
        # The run log alone: the terminal gets the command's one line (and with -v, the traceback)
        handler.emit(logging.makeLogRecord({"msg": ended + (f"\n{exc.details}" if isinstance(exc, WorkError) else ""),
                                            "levelno": logging.ERROR, "levelname": "ERROR"}))
        raise
    else:
        logging.getLogger("prepare").info("done")
    finally:
        _RUN_LOGS.remove(handler)
        root.removeHandler(handler)
        root.setLevel(level)
        for console, before in consoles.items():
            console.setLevel(before)
        handler.close()


def _quiet(ctx, param, value):
    if value:
        from .core.executor import QUIET
        before = os.environ.get(QUIET)
        os.environ[QUIET] = "1"  # workers inherit it; the command's end restores it (a program may call main twice)
        ctx.call_on_close(lambda: os.environ.update({QUIET: before}) if before is not None else os.environ.pop(QUIET))


def _verbosity(verbose: bool) -> None:
    logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(message)s", stream=sys.stderr)
    if verbose:
        logging.getLogger().setLevel(logging.INFO)
    else:  # FFmpeg's own complaints about a damaged video; the rejection message says it in one line
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")


@click.group(cls=Commands, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 120})
@click.version_option(__version__, prog_name="prepare")
@click.option("-v", "--verbose", is_flag=True, help=HELP_VERBOSE)
@click.option("-q", "--quiet", is_flag=True, expose_value=False, is_eager=True, callback=_quiet, help=HELP_QUIET)
def main(verbose):
    """Turn action-recognition recordings into clean multi-action motion shards.

    Stages: index -> extract -> filter -> shard -> report (run them all with `prepare run`).
    Every command takes -v and -q, before or after its name.
    Example: prepare run --dataset charades --raw RAW --work WORK
    """
    _verbosity(verbose)


def _report(result, work):
    _say(f"{result.stage}: {'up to date' if result.skipped else 'done'}")
    for note in result.notes:
        _say(f"  {note}")
    _warn_out_of_date(work)


def _warn_out_of_date(work, stopped: str | None = None) -> None:
    from .pipeline import out_of_date
    if (line := out_of_date(work, stopped=stopped)) is not None:
        _say(f"warning: {line}", always=True)


@main.command()
@dataset_option
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path), help="Folder to write.")
@click.option("--videos", type=click.IntRange(min=1), default=None,
              help="How many videos or recordings [default: one of each kind of problem].")
@click.option("--seconds", type=click.FloatRange(min=7), default=None,
              help="Make every video this long [default: 6-10 s each; not with --profile eval].")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--profile", type=click.Choice(["default", "eval"]), default="default", show_default=True,
              help="default: a few videos, each planting the problems the pipeline handles; eval: 560 mostly clean "
                   "videos of 32 varied action classes (100+ instances each, 4-8 actions per video) for "
                   "evaluating motion models.")
@click.option("--jobs", type=click.IntRange(min=1), default=1, show_default=True,
              help="Worker processes writing the videos.")
@_domain_errors
def sample(dataset, out, videos, seconds, seed, profile, jobs):
    """Write the embedded sample raw dataset (deterministic; a few MB, or 0.6 GB with --profile eval).

    Example: prepare sample --dataset charades --out build/sample-raw
    """
    from . import sample as samples
    if seconds is not None and profile == "eval":
        raise click.BadParameter("the eval profile draws each video's length itself", param_hint="--seconds")
    name = "charades" if dataset == "sample" else dataset
    samples.write(name, out, videos, seed, seconds, jobs, profile=profile)
    click.echo(f"wrote the {name} sample to {out}", err=True)


@main.command()
@recorded_dataset_option
@recorded_raw_option
@stage_options
@_domain_errors
def index(dataset, raw, how):
    """List every video with the inputs found, its rate, length and actions (WORK/index/videos.csv)."""
    from .pipeline import run as run_stage
    dataset, raw = _recorded(how.work, dataset, raw)
    _report(run_stage(_context(how, raw=raw, stage="index"), "index", dataset, raw), how.work)


dry_run_option = click.option("--dry-run", is_flag=True,
                              help="Print what these settings would keep and drop, per reason, and write nothing.")
plot_option = click.option("--plot", type=click.Path(dir_okay=False, path_type=Path), default=None,
                           help="With --dry-run: also draw the frames kept and dropped per reason, as the filter ran "
                                "and as proposed, into this PNG file.")


def _stage_command(name, doc, dry_run=False):
    @main.command(name=name, help=doc)
    @stage_options
    @body_option
    @_domain_errors
    def command(how, body_models, dry_run=False, plot=None):
        from .pipeline import run as run_stage
        ctx = _context(how, body_models, stage=name, keep=not dry_run)
        if plot is not None and not dry_run:
            raise click.UsageError("--plot goes with --dry-run")
        if dry_run:
            from .pipeline import summary
            from .pipeline.selection import dry_run as judge
            counts, limits = judge(ctx, ctx.params[name])
            click.echo(summary.dry_run(counts, limits))
            if plot is not None:
                from .outputs import pages
                pages.dry_run(ctx.upstream(name)["counts"], counts, plot, " ".join(how.overrides) or "the same settings")
                click.echo(f"plot: {plot}", err=True)
            return
        _report(run_stage(ctx, name), how.work)
    return plot_option(dry_run_option(command)) if dry_run else command


_stage_command("extract", "Per video: the subject's fit, projected joints and matching keypoints (WORK/extract/).")
_stage_command("filter", "Flag bad frames, split at them and remap actions (WORK/filter/selection.csv, frames.csv).\n\n"
               "Example: prepare filter --work WORK --set filter.tau=1.5 --dry-run", dry_run=True)
_stage_command("shard", "Write the kept segments as HDF5 shards with a manifest (WORK/shards/).")
_stage_command("report", "Write the filtered-frame report: WORK/reports/index.html, plots, overlays, CSV tables.")


@main.command()
@click.option("--dataset", type=click.Choice(DATASETS), default=None,
              help="Which raw layout (manifests/<dataset>.toml) [default: the one --recipe gives, else the one "
                   "WORK/index recorded].")
@click.option("--raw", type=click.Path(exists=True, file_okay=False), default=None,
              help="The raw dataset folder [default: the one WORK/index recorded; with --recipe, required].")
@stage_options
@body_option
@click.option("--until", type=click.Choice(list(STAGE_BY_NAME)), default="report", show_default=True,
              help="Stop after this stage.")
@click.option("--no-report", is_flag=True, help="Stop after shard (the same as --until shard): a quick tau sweep.")
@click.option("--recipe", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Rebuild the dataset a recipe describes (`prepare recipe`): its layout and settings, after "
                   "checking RAW against its fingerprints; the shards are then compared with its sha256s.")
@_domain_errors
def run(dataset, raw, how, body_models, until, no_report, recipe):
    """Run every stage: index, extract, filter, shard, report.

    Each stage does no work when its inputs and settings are unchanged. In a WORK made before, --dataset and
    --raw default to those its index recorded.
    Example: prepare run --dataset charades --raw RAW --work WORK --jobs 4
    """
    from .core.executor import default_jobs
    from .pipeline import recipe as recipes, run_all
    until = "shard" if no_report else until

    def context(settings=None):
        return _context(how if settings is None else dataclasses.replace(how, config=settings), body_models, raw)

    def stages(ctx, dataset):
        with _run_log(how.work):
            results = run_all(ctx, dataset, raw, until)
            if results[-1].stage == "report":
                # in this WORK (the manifest names the folder it was written in, which a copied WORK is not)
                page = Path(results[-1].manifest["index"]).name
                _say(f"report: {Path(how.work) / STAGE_BY_NAME['report'].folder / page}", always=True)
            _warn_out_of_date(how.work, stopped=results[-1].stage)
        return results

    if recipe is None:
        dataset, raw = _recorded(how.work, dataset, raw, missing="; or give --recipe")
        stages(context(), dataset)
        return
    if how.config is not None:
        raise click.UsageError("--recipe gives every setting; leave --config out")
    if raw is None:
        raise click.UsageError("Missing option '--raw' (the RAW to rebuild the recipe's dataset from).")
    recipes.rebuild(recipe, raw, context, stages, dataset, how.overrides, how.jobs or default_jobs(),
                    say=lambda line: click.echo(line, err=True))


@main.command()
@work_option
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path), help="The recipe file to write.")
@jobs_option
@_domain_errors
def recipe(work, out, jobs):
    """Write a recipe: everything needed to rebuild WORK's dataset exactly, without the licensed data.

    It holds the layout, the settings, each kept sequence and dropped frame, each shard's sha256 and a
    fingerprint of every raw input (no pixel, keypoint or body parameter). Rebuild with
    `prepare run --recipe recipe.json --raw RAW --work NEW`.
    Example: prepare recipe --work build/sample --out recipe.json
    """
    from .core import manifest
    from .pipeline import recipe as recipes
    from .core.executor import default_jobs
    made = recipes.build(work, jobs or default_jobs())
    manifest.write_json(out, made)
    click.echo(f"{out}: {len(made['sequences'])} sequences, {len(made['videos'])} videos, "
               f"{out.stat().st_size / 1e3:,.0f} kB", err=True)


@main.command()
@click.option("--work", required=True, type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="A work folder.")
@click.option("--dataset", type=click.Choice(DATASETS), default=None,
              help="The raw layout [default: the one the WORK was indexed with].")
@click.option("--raw", type=click.Path(exists=True, file_okay=False), default=None,
              help="The raw dataset folder [default: the one the WORK was indexed from].")
@config_option
@set_option
@click.option("--json", "as_json", is_flag=True, help="One JSON object: each stage, whether it is up to date, why not.")
@click.option("--exit-code", is_flag=True,
              help=f"Exit {PENDING} when `prepare run` would redo a stage, 0 when WORK is up to date (1 and 2 keep "
                   "their meanings: an error, bad usage).")
@_domain_errors
def status(work, dataset, raw, config, overrides, as_json, exit_code):
    """Say for each stage whether `prepare run` (with these settings) would redo it, and why; nothing runs.

    Exits 0 either way, unless --exit-code (3: work pending), as `git diff --exit-code`.
    Example: prepare status --work build/sample --set filter.tau=1.5
    """
    from .pipeline import recorded, status as judge
    dataset, raw, said = recorded(work, dataset, raw)
    if not dataset or not raw:
        raise click.UsageError(f"{work} holds no complete index: give --dataset and --raw")
    for line in said:
        if line.startswith("warning:"):
            click.echo(line, err=True)
    found = judge(_context(StageOptions(work, config, overrides, None, None, False), keep=False), dataset, raw)
    if as_json:
        click.echo(json.dumps({"work": str(work), "dataset": dataset, "raw": str(raw), "stages": [
            {"stage": name, "up_to_date": reason is None, "why": reason} for name, reason in found]}, indent=2))
    else:
        for name, reason in found:
            click.echo(f"{name:<8} {'up to date' if reason is None else 'would run: ' + reason}")
    if exit_code and any(reason is not None for _, reason in found):
        raise click.exceptions.Exit(PENDING)


@main.command()
@click.argument("first", type=click.Path(exists=True, path_type=Path))
@click.argument("second", type=click.Path(exists=True, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="One JSON object: whether they differ, and each difference.")
@_domain_errors
def diff(first, second, as_json):
    """Say where two builds differ: each a WORK folder or a recipe file.

    Parameters, videos, frames kept per reason, sequences, actions and shard bytes, one line each; exit 1
    when they differ. Example: prepare diff build/sample recipe.json
    """
    from .pipeline import recipe as recipes
    found = recipes.differences(recipes.load(first), recipes.load(second))
    lines = [recipes.described(difference) for difference in found]
    if as_json:
        click.echo(json.dumps({"first": str(first), "second": str(second), "same": not found, "differences": [
            {**difference, "line": line} for difference, line in zip(found, lines)]}, indent=2, ensure_ascii=False))
        raise click.exceptions.Exit(1 if found else 0)
    for line in lines:
        click.echo(line)
    if lines:
        raise click.exceptions.Exit(1)
    click.echo(f"{first} and {second} are the same build", err=True)


@main.command()
@click.argument("stage", required=False, type=click.Choice([*STAGE_BY_NAME, "train"]))
@config_option
@set_option
@click.option("--work", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="A work folder: its kept settings (WORK/params.toml) come after the stage files.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object: {stage: {key: {value, source}}}.")
@_domain_errors
def params(stage, config, overrides, work, as_json):
    """Print the resolved stage settings and where each comes from (stage file, --config or --set).

    With --work, a WORK's kept settings (WORK/params.toml) come after the stage files. `params train`: the
    trainer's (stages/train.toml, then a trainer --config, then --set model.KEY=VALUE or train.KEY=VALUE).

    Example: prepare params filter --work WORK --set filter.tau=1.5
    """
    from .core.params import toml_value
    if stage == "train":
        from .core.params import load_trainer, split
        if work is not None:
            raise click.UsageError("--work holds stage settings; the trainer's come from --config and --set")
        from_config = trainer_config(config)
        given = {split(text)[0].rpartition(".")[2]: "--set" for text in overrides}
        from_file = {split(text)[0].rpartition(".")[2]: str(config) for text in from_config}
        resolved = {table: {key: (value, given.get(key) or from_file.get(key) or "stages/train.toml")
                            for key, value in entries.items()}
                    for table, entries in load_trainer([*from_config, *overrides]).items()}
    else:
        from .core.params import resolve
        from .pipeline import staged
        staged(overrides)
        values, sources = resolve(tuple(STAGE_BY_NAME), overrides, config, work)
        resolved = {name: {key: (value, sources[name][key]) for key, value in values[name].items() if key != "version"}
                    for name in ([stage] if stage else list(STAGE_BY_NAME))}
    if as_json:
        click.echo(json.dumps({table: {key: {"value": value, "source": str(source)} for key, (value, source)
                                       in entries.items()} for table, entries in resolved.items()}, indent=2,
                              ensure_ascii=False))
        return
    for table, entries in resolved.items():
        for key, (value, source) in entries.items():
            click.echo(f"{table}.{key} = {toml_value(value)}    # {source}")


@main.command()
@shards_option()
@click.option("--json", "as_json", is_flag=True, help="One JSON object: whether the shards match, and each problem.")
@_domain_errors
def verify(shards, as_json):
    """Re-hash every shard against its manifest and check the schema and frame accounting.

    Exits 1 naming the file on any mismatch. Example: prepare verify --shards WORK/shards
    """
    from .pipeline.shard import verify as check
    _warn_out_of_date(Path(shards).parent)
    problems = check(shards)
    if as_json:
        click.echo(json.dumps({"shards": str(shards), "ok": not problems, "problems": problems}, indent=2,
                              ensure_ascii=False))
        raise click.exceptions.Exit(1 if problems else 0)
    for problem in problems:
        click.echo(problem, err=True)
    if problems:
        raise click.exceptions.Exit(1)
    click.echo(f"{shards}: all shards match the manifest", err=True)


@main.command()
@shards_option()
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="The run folder: config.json, checkpoint.pt, log.csv, loss.png (and tensorboard/ when "
                   "TensorBoard is installed).")
@click.option("--model", type=click.Choice(["rtvae", "rtvae-single", "actor-multi", "actor"]), default=None,
              help="RTVAE-Multi, RTVAE-Single (single-action windows), or the ACTOR baselines "
                   "[default: rtvae; on --resume the run's own].")
@click.option("--steps", type=click.IntRange(min=1), default=None,
              help="Train until this step [default: stages/train.toml; on --resume the run's own].")
@click.option("--config", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None, is_eager=True,
              callback=_trainer_config,
              help="A TOML file of trainer settings, [model] and [train] tables as in stages/train.toml; "
                   "--set wins over it. On --resume: settings to change on purpose, as --set.")
@click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE", is_eager=True, callback=_trainer_settings,
              help="Override a model or training setting, e.g. --set model.latent_stats=average --set train.lr=1e-4 "
                   "(repeatable). On --resume: the settings to change on purpose.")
@unchecked_device_option
@grouped("start", _start,
         click.option("--resume", is_flag=True,
                      help="Continue from OUT/checkpoint.pt exactly where it stopped, with the run's own settings."),
         click.option("--force", is_flag=True,
                      help="Start again from scratch in an OUT that holds a run (its files are overwritten); without "
                           "it such an OUT is refused."))
@_domain_errors
def train(shards, out, model, steps, config, overrides, device, start):
    """Train RTVAE-Multi (or an ACTOR baseline) on prepared shards.

    Shows a progress bar on a terminal and a log line every log_every steps; Ctrl-C saves a checkpoint.

    Example: prepare train --shards build/sample/shards --out build/runs/sample --steps 300
    """
    overrides = [*trainer_config(config), *overrides]  # each checked by its option, before torch loads
    from .rtvae.runs import check_start
    check_start(shards, out, start)  # a mistake is answered before torch loads
    device = _device(click.get_current_context(), None, device)
    from .rtvae import train as trainer
    _warn_out_of_date(Path(shards).parent)
    try:
        trainer.train(shards, out, model, [*overrides, *([f"train.steps={steps}"] if steps is not None else [])],
                      device, start, say=_say, progress=True)
    except trainer.Interrupted as stopped:
        click.echo(str(stopped), err=True)
        raise click.exceptions.Exit(130) from None
    click.echo(f"log: {out / trainer.LOG}, plot: {out / trainer.PLOT}", err=True)
    click.echo(f"checkpoint: {out / trainer.CHECKPOINT}", err=True)


@main.command()
@click.option("--format", "fmt", type=click.Choice(["humanml3d"]), default="humanml3d", show_default=True,
              help="The dataset layout: humanml3d, the one T2M, MDM, T2M-GPT, MoMask and MotionGPT read.")
@shards_option()
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="The dataset folder: new_joint_vecs/, new_joints/, joints/, texts/, Mean.npy, Std.npy, the split "
                   "lists, index.csv and manifest.json. An earlier export there is replaced; any other folder "
                   "that is not empty is refused.")
@click.option("--body-models", type=click.Path(exists=True, file_okay=False), default=None,
              help="Where the SMPL / SMPL-X model files are (smpl/SMPL_NEUTRAL.pkl, smplx/SMPLX_NEUTRAL.npz) "
                   "[default: $PREPARE_BODY_MODELS, else RAW/body_models of the WORK the shards were made in; "
                   "without one, the SMPL rest skeleton].")
@click.option("--val", type=click.FloatRange(0, 1, max_open=True), default=0.15, show_default=True,
              help="The share of train videos held out as val.txt (by a stable hash of the video id, as "
                   "train.holdout holds them out).")
@click.option("--no-mirror", is_flag=True, help="Leave out the M-prefixed left/right mirrored copies.")
@jobs_option
@_domain_errors
def export(fmt, shards, out, body_models, val, no_mirror, jobs):
    """Write the shards as a text-to-motion dataset that other codebases train on.

    Each sequence is resampled to 20 fps, its SMPL body joints turned Y up, cut at action boundaries into clips
    of 40-196 feature rows (41-197 frames), and given HumanML3D's 263 features, a caption naming its actions in
    order and a line per action with its span. A rerun with the same shards does no work.

    Example: prepare export --format humanml3d --shards build/sample/shards --out build/humanml3d
    """
    from .outputs import humanml3d_dataset as dataset
    _warn_out_of_date(Path(shards).parent)
    from .core.executor import default_jobs
    dataset.export(shards, out, body_models, dataset.Settings(val=val, mirror=not no_mirror), say=_say,
                   jobs=jobs or default_jobs())


@main.command()
@click.option("--checkpoint", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="RUN/checkpoint.pt written by `prepare train`.")
@click.option("--actions", required=True, metavar="ACTION[:FRAMES],...",
              help="The ordered actions, each a code or a class name (case-insensitive; a part of a name the "
                   "checkpoint knows will do) with an optional frame count, e.g. c097:60,c151:90,c083 or "
                   "'walk:60,sitting' (only the last may omit its count and takes the rest). Without counts the "
                   "model decides the timing.")
@click.option("--frames", type=click.IntRange(min=1), default=None,
              help="How many frames to generate [default: the sum of the frame counts].")
@click.option("--chunk", type=click.IntRange(min=1), default=64, show_default=True,
              help="RTVAE: frames decoded per step of the recurrence (memory stays constant whatever --frames). "
                   "The ACTOR models decode all frames at once and take no frame counts.")
@grouped("to", Output,
         click.option("--out", required=True, type=click.Path(path_type=Path),
                      help="FILE.npz (camera coordinates, as the shards), FILE.amass.npz (AMASS, Z-up), FILE.bvh "
                           "(Y-up), FILE.npy (SMPL joint positions, Y-up), FILE.zip (a PLY mesh per frame, Y-up; needs "
                           "a body model), or a folder with --format mesh."),
         click.option("--format", "fmt", type=click.Choice(["npz", "amass", "bvh", "joints", "mesh"]), default=None,
                      help="Output format [default: from the file name]."),
         click.option("--preview", type=click.Path(dir_okay=False, path_type=Path), default=None,
                      help="Also write a skeleton animation, FILE.mp4 or FILE.gif, with each frame's action written "
                           "on it."),
         body_option)
@click.option("--seed", type=int, default=0, show_default=True)
@device_option
@_domain_errors
def generate(checkpoint, actions, frames, chunk, to, seed, device):
    """Generate motion for an ordered list of actions and any number of frames.

    Example: prepare generate --checkpoint build/runs/sample/checkpoint.pt --actions c097,c151 --frames 300
    --out walk-sit.bvh --preview walk-sit.mp4 (frame counts, c097:120,c151, only for a model trained with
    model.timing=spans)
    """
    from .outputs import export
    from .rtvae import generate as gen
    out, preview, body_models = to.out, to.preview, to.body_models
    fmt = export.format_for(out, to.fmt)
    targets = [out] if fmt != "mesh" or out.suffix.lower() == ".zip" else []
    if preview is not None:
        export.check_preview(preview)
        targets.append(preview)
    for target in targets:
        if not target.parent.is_dir():
            raise PrepareError(target.parent, "the output folder does not exist")
    names, ends, frames = gen.parse_actions(actions, frames)
    motion = gen.generate(checkpoint, names, frames, seed, device, chunk, ends)
    export.write(out, motion, fmt, body_models, say=_say)
    spans = ", ".join(f"{code} frames {start}–{end - 1}" for code, start, end in
                      zip(motion["actions"], [0, *motion["ends"][:-1]], motion["ends"]))
    click.echo(f"wrote {frames} frames of {spans} ({motion['timing']} timing) to {out}", err=True)
    if motion["note"]:
        click.echo(motion["note"], err=True)
    if preview is not None:
        export.write_preview(preview, motion, body_models)
        click.echo(f"preview: {preview}", err=True)


@main.command("train-recognizer")
@shards_option("A shards folder (with manifest.json): trained on its train split, scored on its test split.")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="The run folder: recognizer.pt and recognizer.json (its accuracies).")
@click.option("--steps", type=click.IntRange(min=1), default=1000, show_default=True, help="Optimiser steps.")
@click.option("--batch-size", type=click.IntRange(min=1), default=16, show_default=True)
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=1e-2, show_default=True)
@click.option("--frames", type=click.IntRange(min=2), default=60, show_default=True,
              help="Window length: the recogniser sees at most this many frames of one action.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@device_option
@_domain_errors
def train_recognizer(shards, out, steps, batch_size, lr, frames, seed, device):
    """Train the action recogniser that scores generated motion (an ST-GCN on real single-action windows).

    Example: prepare train-recognizer --shards build/sample/shards --out build/runs/recognizer
    """
    from .rtvae.recognition import RECOGNIZER, Schedule, train_recognizer as fit
    fit(shards, out, Schedule(steps=steps, batch_size=batch_size, lr=lr, seed=seed, num_frames=frames), device,
        say=_say)
    click.echo(f"recogniser: {out / RECOGNIZER}", err=True)


@main.command()
@click.option("--checkpoint", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="RUN/checkpoint.pt written by `prepare train`.")
@shards_option("A shards folder with the classes the checkpoint knows.")
@click.option("--recognizer", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="RUN/recognizer.pt from `prepare train-recognizer`: run the paper's metrics (accuracy, FID, "
                   "diversity, multimodality, semantic consistency). Without it: the reconstruction error.")
@click.option("--split", type=click.Choice(["train", "test"]), default="test", show_default=True,
              help="Without --recognizer: which split to evaluate on.")
@grouped("asked", dict,  # the protocol's options, as evaluate() takes them
         click.option("--frames", type=click.IntRange(min=1), default=60, show_default=True,
                      help="With --recognizer: the length of the generated sequences (the conditioning windows')."),
         click.option("--repetitions", type=click.IntRange(min=1), default=20, show_default=True,
                      help="With --recognizer: generations per window; metrics are the mean ± its Student-t "
                           "95 % interval over the repetitions."),
         click.option("--match", type=click.Choice(["ordered", "set"]), default="ordered", show_default=True,
                      help="With --recognizer: semantic consistency wants the label lists equal in order, or as "
                           "sets."),
         click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
                      help="With --recognizer: the seed of the generations and of the metrics' random pairs."),
         click.option("--timing", type=click.Choice(["untimed", "timed"]), default="untimed", show_default=True,
                      help="With --recognizer: untimed, the paper's setting (the generator gets the labels and the "
                           "length; segments are found by aligning the recogniser's per-frame scores), or timed "
                           "(each action's frames given; only for a model trained with model.timing=spans)."),
         click.option("--latents", type=click.Choice(["prior", "posterior"]), default="prior", show_default=True,
                      help="With --recognizer: generate from the prior, or decode the posterior mean of each real "
                           "window (the reference that generation is compared against)."),
         click.option("--min-segment", type=click.IntRange(min=1), default=15, show_default=True,
                      help="With --recognizer: the shortest action segment, in frames, that is scored."))
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the results to this JSON file.")
@device_option
@_domain_errors
def evaluate(checkpoint, shards, recognizer, split, asked, json_path, device):
    """Score a trained generator: the paper's metrics with --recognizer, else its reconstruction error
    (the MSE of standardised features, as the loss).

    Example: prepare evaluate --checkpoint build/runs/sample/checkpoint.pt --shards build/sample/shards
    --recognizer build/runs/recognizer/recognizer.pt
    """
    if recognizer is None:
        from .rtvae.train import evaluate_checkpoint
        result = evaluate_checkpoint(checkpoint, shards, split, device)
        click.echo(f"{checkpoint} (step {result['step']}): reconstruction MSE {result['rc']:.5f} "
                   f"(standardised features) on {result['sequences']} {split} sequences")
    else:
        from .rtvae import evaluate as protocol
        result = protocol.evaluate(checkpoint, recognizer, shards, device=device, say=_say, **asked)
        click.echo(protocol.format_results(result))
    if json_path is not None:
        from .core.manifest import write_json
        write_json(json_path, result)


@main.command()
@shards_option("The shard set every model is trained and scored on (e.g. the PROX evaluation sample's).")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="The report folder: table2-6.md/.csv, figure5.png, report.md, and runs/ (resumable).")
@click.option("--subset-shards", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="A second shard set for table 6 (the paper's 30 most frequent Charades classes).")
@click.option("--set", "overrides", multiple=True, metavar="paper.KEY=VALUE",
              help="Override the profile's settings, e.g. --set paper.seeds=5 --set paper.steps=20000.")
@click.option("--profile", type=click.Choice(["cpu", "gpu"]), default="cpu", show_default=True,
              help="cpu: stages/paper.toml, sized for 2 cores; gpu: stages/paper-gpu.toml over it, sized for one GPU "
                   "(all models training side by side; use with --device cuda).")
@click.option("--jobs", type=click.IntRange(min=1), default=None,
              help="Trainings and evaluations run at a time, each in its own process [default: the number of cores; "
                   "with --device cuda the profile's paper.jobs].")
@click.option("--sweep", is_flag=True,
              help="Instead of the tables: choose RTVAE-Multi's and ACTOR-Multi's lr and KL weight on a validation "
                   "split held out of train (paper.holdout; paper.sweep_lr x paper.sweep_kl_weight, the same steps); "
                   "writes OUT/sweep.md; stages/paper.toml's tuned_rtvae / tuned_actor carry the choice.")
@device_option
@_domain_errors
def paper(shards, out, subset_shards, overrides, profile, jobs, sweep, device):
    """Regenerate the paper's tables 2-6 and figure 5: train every model and ablation with several seeds and
    score them with a recogniser trained on the real data.

    Every model is scored untimed (the paper's setting: no model is told each action's frames), and the
    multi-action tables also timed. Each cell: the mean over the seeds with its Student-t 95 % interval;
    orderings are decided on paired differences.

    Example: prepare paper --shards build/eval/shards --out build/paper
    """
    from .rtvae import paper as report
    if sweep:
        if subset_shards:
            raise click.UsageError("--sweep tunes on --shards alone: leave out --subset-shards")
        report.sweep(shards, out, list(overrides), device, jobs, say=_say, profile=profile)
        return
    report.run(shards, out, list(overrides), subset_shards, device, jobs, say=_say, profile=profile)


@main.command()
@click.option("--work", required=True, type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="A prepared work folder.")
@click.argument("video_id", required=False)
@click.option("--frames", is_flag=True, help="With VIDEO_ID: also each dropped frame, with its bad joints, median "
                                             "deviation, head size and why (judged again from its extract file).")
@click.option("--json", "as_json", is_flag=True, help="One JSON object: the dataset's totals, or the video's runs, "
                                                      "segments and dropped actions (frames as start, end excluded).")
@_domain_errors
def inspect(work, video_id, frames, as_json):
    """Summarise a prepared work folder, or tell one video's filtering story (its dropped runs and why),
    with what each reason code shown means.

    Example: prepare inspect --work build/sample S0002 --frames
    """
    from .pipeline import summary
    if frames and not video_id:
        raise click.UsageError("--frames lists one video's frames: give its VIDEO_ID")
    if frames and as_json:
        raise click.UsageError("--frames is for reading; --json gives the video's runs")
    if as_json:
        click.echo(json.dumps(summary.facts(work, video_id), indent=2, ensure_ascii=False))
        return
    click.echo(summary.video(work, video_id, frames) if video_id else summary.dataset(work))


def _verbose_after_the_command(ctx, param, value):
    if value:
        _verbosity(True)


for _command in main.commands.values():  # -v and -q after the subcommand too: prepare filter --work W -v
    _command.params.append(click.Option(["-v", "--verbose"], is_flag=True, expose_value=False, is_eager=True,
                                        callback=_verbose_after_the_command, help=HELP_VERBOSE))
    _command.params.append(click.Option(["-q", "--quiet"], is_flag=True, expose_value=False, is_eager=True,
                                        callback=_quiet, help=HELP_QUIET))


if interrupts.loaded(_LOADING):  # Ctrl-C while the modules loaded: nothing was done yet
    click.echo(interrupts.NOT_BEGUN, err=True)
    raise SystemExit(interrupts.STATUS)


if __name__ == "__main__":
    main()
