"""Suite-wide order: the tests marked ``longest`` start first, so that under ``-n 2`` (the
Makefile's ``make test``, ``--dist worksteal``) each runs beside the rest of the suite instead
of alone at its end."""

from __future__ import annotations


def pytest_configure(config):
    config.addinivalue_line("markers", "longest: a test of minutes; it is started first")


def pytest_collection_modifyitems(session, config, items):
    items.sort(key=lambda item: item.get_closest_marker("longest") is None)  # stable: the rest keep their order
