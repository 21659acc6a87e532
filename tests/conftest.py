import pytest

from support import Procs


@pytest.fixture
def procs():
    group = Procs()
    try:
        yield group
    finally:
        group.close()


@pytest.fixture
def router(procs):
    """A real ``d2s2-router`` process on a free loopback port; yields its endpoint."""
    _, endpoint = procs.router()
    return endpoint
