"""Shared fixtures: the sample raw datasets, written once per session, and their prepared work folders."""

from __future__ import annotations

import lzma
from pathlib import Path

import pytest

from prepare import sample
from prepare.pipeline import Context, parameters, run_all

DATA = Path(__file__).parent / "data"


def official_csv(split: str) -> str:
    """The official Charades v1 annotation file of ``split`` ("train" or "test"), whole: 9,848 videos in all
    (tests/data/charades_full, xz-compressed)."""
    return lzma.decompress((DATA / "charades_full" / f"Charades_v1_{split}.csv.xz").read_bytes()).decode("utf-8")


def make_context(work: Path, overrides=(), jobs: int = 1, force: bool = False) -> Context:
    return Context(Path(work), parameters(overrides), jobs, force)


# A test that takes one of these (directly or through another fixture) prepares a dataset or trains a
# model: it is marked slow, and `make test-fast` (pytest -m "not slow") leaves it out; a test that does
# such work itself carries @pytest.mark.slow.
SLOW_FIXTURES = {"charades_raw", "prox_raw", "charades_work", "prox_work", "shards", "edited_work", "prepared",
                 "resampled", "cluster", "trained", "trained_with_spans", "checkpoint", "recognizer", "eval_shards"}
SLOW_FILES = {"test_paper.py", "test_make.py"}  # whole-command tests


def pytest_collection_modifyitems(config, items):
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())) or item.path.name in SLOW_FILES:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def charades_raw(tmp_path_factory) -> Path:
    return sample.write("charades", tmp_path_factory.mktemp("charades-raw"))


@pytest.fixture(scope="session")
def prox_raw(tmp_path_factory) -> Path:
    return sample.write("prox", tmp_path_factory.mktemp("prox-raw"))


@pytest.fixture(scope="session")
def charades_work(charades_raw, tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("charades-work")
    run_all(make_context(work, jobs=2), "charades", charades_raw)
    return work


@pytest.fixture(scope="session")
def prox_work(prox_raw, tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("prox-work")
    run_all(make_context(work), "prox", prox_raw)
    return work


@pytest.fixture(scope="session")
def shards(charades_work) -> Path:
    """The Charades sample's shards."""
    return charades_work / "shards"


@pytest.fixture(scope="session")
def eval_shards(tmp_path_factory) -> Path:
    """A small evaluation sample (96 videos of 32 classes) through the pipeline."""
    raw = sample.write("charades", tmp_path_factory.mktemp("eval-raw"), videos=96, jobs=2, profile="eval")
    work = tmp_path_factory.mktemp("eval-work")
    run_all(make_context(work, jobs=2), "charades", raw, "shard")
    return work / "shards"
