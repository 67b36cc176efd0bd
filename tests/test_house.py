"""The house rules the code keeps: each stage's tables are opened by name in the stage that writes them
alone (every other module reads them through that stage's readers), and functions take few parameters."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

from prepare.rules.scores import SCORES

PREPARE = Path(__file__).resolve().parent.parent / "prepare"

# A file a stage writes in WORK -> the modules that may name it (the stage; for a format, its module).
OWNERS = {
    "videos.csv": {"pipeline/index.py", "pipeline/selection.py"},  # index's listing and filter's accounting
    "classes.csv": {"pipeline/index.py"},
    "selection.csv": {"pipeline/selection.py"},
    "frames.csv": {"pipeline/selection.py"},
    "actions_dropped.csv": {"pipeline/selection.py"},
    "sequences.csv": {"pipeline/shard.py"},
    "manifest.json": {"outputs/shards.py"},  # the shard folder's manifest: the shard format's
    "index.html": {"pipeline/report.py", "outputs/pages.py"},  # the report's page, and its template
}
MAX_PARAMETERS = 8


def _modules():
    for path in sorted(PREPARE.rglob("*.py")):
        yield path.relative_to(PREPARE).as_posix(), ast.parse(path.read_text(encoding="utf-8"))


def test_no_module_names_another_stages_files():
    named = [f"{module}:{node.lineno} names {node.value}" for module, tree in _modules() for node in ast.walk(tree)
             if isinstance(node, ast.Constant) and node.value in OWNERS and module not in OWNERS[node.value]]
    assert not named, "read them through the stage that writes them:\n" + "\n".join(named)


# Modules that may make a csv writer or reader of their own: the cells' one home, the trainer's log (numbers
# only), and the readers and writer of a public format (Charades' and PROX's own files, as their tools write them).
RAW_CSV = {"core/manifest.py", "rtvae/train.py", "formats/charades.py", "formats/prox.py"}


def test_every_table_the_tool_writes_goes_through_the_safe_cells():
    found = [f"{module}:{node.lineno} csv.{node.func.attr}" for module, tree in _modules() for node in ast.walk(tree)
             if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
             and isinstance(node.func.value, ast.Name) and node.func.value.id == "csv" and module not in RAW_CSV]
    assert not found, "write and read tables with manifest.csv_writer / manifest.csv_rows:\n" + "\n".join(found)


def test_no_function_takes_more_than_eight_parameters():
    found = []
    for module, tree in _modules():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                a = node.args
                names = [*a.posonlyargs, *a.args, *a.kwonlyargs, *filter(None, [a.vararg, a.kwarg])]
                if names and names[0].arg in ("self", "cls"):
                    names = names[1:]
                if len(names) > MAX_PARAMETERS:
                    found.append(f"{module}:{node.lineno} {node.name} takes {len(names)}")
    assert not found, f"more than {MAX_PARAMETERS} parameters (group them): {found}"


def _defaults(cls) -> dict:
    return {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}


def test_the_settings_classes_default_to_the_stage_files():
    """The user-visible defaults are the TOML files in stages/; the dataclasses built from them give the
    same values when made without them (FilterParams(), ModelConfig(), TrainConfig())."""
    from prepare.core import params as settings
    from prepare.pipeline import parameters
    from prepare.rules.quality import FilterParams
    from prepare.rtvae.model import ModelConfig
    from prepare.rtvae.train import TrainConfig
    trainer = settings.load_trainer((), {}, None)
    filter_file = {k: tuple(v) if isinstance(v, list) else v for k, v in parameters()["filter"].items()}
    for cls, table, elsewhere in [(FilterParams, filter_file, {"version", *(f"max_{s}" for s in SCORES)}),
                                  (ModelConfig, trainer["model"], set()), (TrainConfig, trainer["train"], set())]:
        defaults = _defaults(cls)
        assert {k: defaults[k] for k in defaults.keys() & table.keys()} == \
            {k: table[k] for k in defaults.keys() & table.keys()}, cls.__name__
        assert table.keys() - defaults.keys() - elsewhere <= {"classes"}, cls.__name__  # a list: a factory's


def test_the_known_datasets_are_the_layout_files():
    from prepare.core.layout import DATASETS, MANIFESTS
    assert set(DATASETS) == {p.name[:-len(".toml")] for p in MANIFESTS.iterdir() if p.name.endswith(".toml")}


def test_core_imports_nothing_of_the_project_above_it():
    """``core`` is what every part stands on: the checks of settings whose values another package knows are
    registered by that package (``params.register``), not imported by core."""
    climbing = []
    for module, tree in _modules():
        if module.startswith("core/"):
            climbing += [f"{module}:{node.lineno}" for node in ast.walk(tree)
                         if isinstance(node, ast.ImportFrom) and node.level >= 2]
    assert not climbing, climbing
