"""Shared fixtures: a private artefact cache and one short real-SUMO recording per session."""

from __future__ import annotations

import os

import pytest


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The ``longest`` tests first: pytest-xdist hands out tests in this order, so one worker
    takes the ci-scale pipeline at once while the others share the rest."""
    items.sort(key=lambda item: item.get_closest_marker("longest") is None)


@pytest.fixture(scope="session", autouse=True)
def private_cache(tmp_path_factory):
    """Every test session compiles the network and demand afresh, in its own cache."""
    path = tmp_path_factory.mktemp("cache")
    old = os.environ.get("INTTRAJSIM_CACHE")
    os.environ["INTTRAJSIM_CACHE"] = str(path)
    yield path
    if old is None:
        os.environ.pop("INTTRAJSIM_CACHE", None)
    else:
        os.environ["INTTRAJSIM_CACHE"] = old


@pytest.fixture(scope="session")
def imap(private_cache):
    from inttrajsim.intersection_map import IntersectionMap

    return IntersectionMap()


@pytest.fixture(scope="session")
def paper_plan(imap):
    from inttrajsim.scenario import load_plan

    return load_plan("paper", n_links=imap.n_links)


@pytest.fixture(scope="session")
def short_recording(imap, paper_plan):
    """400 s of demand, seed 1, with SUMO's own speed, acceleration and lane beside ours."""
    from inttrajsim.groundtruth import record_ground_truth
    from inttrajsim.scenario import Scenario

    return record_ground_truth(Scenario(paper_plan, 1, 400.0), imap, progress=False,
                               diagnostics=True)
