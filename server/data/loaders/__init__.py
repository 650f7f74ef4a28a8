"""Readers for real dataset formats; each returns shared.geometry Poses."""
