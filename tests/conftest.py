"""Test-run plumbing only (no fixtures that tests read): the order xdist hands the files out in, and torch's
thread count kept from leaking from one test into the next."""
from __future__ import annotations

import sys

import pytest


def pytest_configure(config):
    # xdist's --dist loadfile hands out files by their number of tests, most first, by default: the few-test files
    # that train or render most (tests marked slow) then start last and the run ends with one worker busy alone.
    # Hand them out in the order pytest_collection_modifyitems leaves instead.
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(session, config, items):
    """Files holding a test marked slow first (each worker then starts on one), the rest after; pytest's order
    within each group and within each file, so module fixtures are built once as before."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)  # stable: False (slow) sorts first


@pytest.fixture(autouse=True)
def _torch_threads_restored():
    """A test that sets torch's thread count (train-pose --threads 2) leaves it as it found it: the next tests in
    the worker would otherwise run with two spinning threads beside the other worker on 2 cores."""
    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else None
    yield
    torch = sys.modules.get("torch")
    if torch is not None and before is not None and torch.get_num_threads() != before:
        torch.set_num_threads(before)
