"""HUNT Gym: eval."""
