"""HUNT Gym: train."""
