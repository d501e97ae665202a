"""Seeded scene generators returning plain data."""
