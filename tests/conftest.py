import sys
from pathlib import Path

# Test tooling (the fault relay) lives beside the tests.
sys.path.insert(0, str(Path(__file__).resolve().parent))

import pytest  # noqa: E402

# Modules whose fixtures that outlive a test count: ours, not pytest's own (tmp_path_factory...).
OURS = ("test_", "conftest", "pytest_plugin")


def pytest_collection_modifyitems(config, items):
    """``--dist loadgroup`` (pyproject): the tests of a file that share a fixture wider than one
    test (a module's flight, a worker's ArduCopter) run on one worker, one group per file; every
    other test goes to whichever worker is free. By file alone, the six benchmark smokes queued on
    one worker for about six minutes while the others idled."""
    for item in items:
        defs = getattr(item, "_fixtureinfo", None)
        if defs is None:
            continue
        for fixturedefs in defs.name2fixturedefs.values():
            fd = fixturedefs[-1]
            if fd.scope != "function" and fd.func.__module__.split(".")[-1].startswith(OURS):
                item.add_marker(pytest.mark.xdist_group(item.module.__name__))
                break
