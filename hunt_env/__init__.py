"""HUNT Gym environments."""
