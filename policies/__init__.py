"""HUNT Gym: policies."""
