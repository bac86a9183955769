"""Shared fixtures: the database backends every database test runs against.

- `postgresql_server` (session): a throwaway PostgreSQL server (tests/pg_server.py), stopped
  when the session ends. Where it cannot start, its tests skip and say why; under CI=true
  they fail instead, since CI must test PostgreSQL.
- `postgresql_url` (session): the URL of that server's own database.
- `postgresql_db`: the URL of a fresh, empty database on it, one per test.
- `db_url`: a fresh results database URL, once on SQLite and once on PostgreSQL.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from pg_server import PostgresServer, ServerUnavailable, start_server

BACKENDS = ("sqlite", "postgresql")


def _in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


@pytest.fixture(scope="session")
def postgresql_server() -> Iterator[PostgresServer]:
    try:
        server = start_server()
    except ServerUnavailable as exc:
        if _in_ci():
            pytest.fail(f"CI needs PostgreSQL and it cannot be started: {exc}", pytrace=False)
        pytest.skip(f"PostgreSQL is not available: {exc}")
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="session")
def postgresql_url(postgresql_server: PostgresServer) -> str:
    return postgresql_server.url


@pytest.fixture
def postgresql_db(postgresql_server: PostgresServer) -> str:
    return postgresql_server.new_database()


@pytest.fixture(params=BACKENDS)
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'results.db'}"
    return request.getfixturevalue("postgresql_server").new_database()
