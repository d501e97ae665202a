"""Seed suites: disjoint ranges, held-out test seeds refused to training callers."""

import itertools

import numpy as np
import pytest

from eval.seeds import SUITES, check_training_seeds, suite_of, suite_seeds, training_seeds


def test_suites_are_disjoint_ranges():
    assert set(SUITES) == {"train", "validation", "test"}
    for a, b in itertools.combinations(SUITES.values(), 2):
        assert a.stop <= b.start or b.stop <= a.start, (a, b)
    firsts = {name: set(suite_seeds(name, 1000)) for name in SUITES}
    for a, b in itertools.combinations(firsts, 2):
        assert not firsts[a] & firsts[b]


def test_suite_seeds_and_membership():
    test = suite_seeds("test", 3)
    assert test == [2_000_000, 2_000_001, 2_000_002]
    assert suite_seeds("test", 2, offset=5) == [2_000_005, 2_000_006]
    assert all(suite_of(s) == "test" for s in test)
    assert suite_of(0) == "train" and suite_of(1_000_000) == "validation" and suite_of(1_500_000) is None
    assert np.int64(2_000_000) in SUITES["test"]
    with pytest.raises(ValueError, match="has 100000 seeds"):
        suite_seeds("test", 10, offset=len(SUITES["test"]) - 5)
    with pytest.raises(ValueError, match="must be one of"):
        suite_seeds("holdout", 1)


def test_training_callers_cannot_use_test_seeds():
    assert training_seeds(3) == [0, 1, 2]
    assert training_seeds(2, suite="validation") == [1_000_000, 1_000_001]
    with pytest.raises(ValueError, match="may not draw from the held-out 'test' suite"):
        training_seeds(5, suite="test", caller="train.ppo")
    with pytest.raises(ValueError, match=r"train.distill may not use test seeds .* got 2: 2000000, 2000007"):
        check_training_seeds([3, 2_000_000, 2_000_007], caller="train.distill")
    assert check_training_seeds(range(3)) == [0, 1, 2]
