"""HUNT Gym: controllers."""
