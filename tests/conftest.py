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


@pytest.fixture
def hosts():
    """Separate network hosts (namespaces) joined by veth links; skipped where they cannot be made."""
    from tools import netns

    reason = netns.unavailable_reason()
    if reason:
        pytest.skip(reason)
    made = netns.Hosts()
    try:
        yield made
    finally:
        made.close()
