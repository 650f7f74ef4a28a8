"""Alembic migrations of the service database (`condo db upgrade`). A package so it ships when installed."""
