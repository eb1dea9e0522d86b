"""Suite-wide setup: how the tests are shared between pytest-xdist workers.

The README runs the suite on two workers (`-n 2`, `--dist loadgroup` in pyproject). Every
test file is one group, so a file's module-scoped fixtures (an object's prepared support, a
running server) are built once, on one worker; the tests sharing the session's freshly
exported model (`tests/model/conftest.exported_model`, about 100 s of export) are one group
across their files, so that export runs once too."""

from __future__ import annotations

import pytest


def pytest_collection_modifyitems(items):
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            shared = "exported_model" in item.fixturenames
            item.add_marker(pytest.mark.xdist_group(
                "exported_model" if shared else item.module.__name__))
