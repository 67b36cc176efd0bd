"""Shared fixtures: the sample raw datasets, written once per session, and their prepared work folders."""

from __future__ import annotations

from pathlib import Path

import pytest

from prepare import sample
from prepare.pipeline import Context, parameters, run_all

DATA = Path(__file__).parent / "data"


def make_context(work: Path, overrides=(), jobs: int = 1, force: bool = False) -> Context:
    return Context(Path(work), parameters(overrides), jobs, force)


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
