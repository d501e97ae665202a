"""Onboard sensors: each takes ground truth and a generator, returns a reading."""
