"""Fixtures of the reconstruction tests: the session's fine-pitch simulated scans, each with
its default reconstruction (``(scan, out)``; made once per session by the ``sims`` fixture)."""

import pytest


@pytest.fixture(scope="module")
def ball(sims):
    return sims.scan("mouseball", 0.1), sims.out("mouseball", 0.1)


@pytest.fixture(scope="module")
def flat(sims):
    return sims.scan("flat", 0.05), sims.out("flat", 0.05)


@pytest.fixture(scope="module")
def tablet(sims):
    return sims.scan("tablet", 0.05), sims.out("tablet", 0.05)
