"""Race tests: every test runs on SQLite and on a real PostgreSQL server (`db_url`, tests/conftest.py; the
postgres cases skip without one unless CONDO_REQUIRE_POSTGRES=1)."""
