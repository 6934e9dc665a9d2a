import numpy as np

from sv.robots.limits import TABLE_I, TABLE_I_DEG
from sv.trajectories import BLOCK, sample_pairs, step_counts, step_schedule


def test_table_i_in_radians():
    assert TABLE_I.shape == (7, 2)
    np.testing.assert_allclose(np.rad2deg(TABLE_I[0]), [-97.5, 97.5])
    assert TABLE_I_DEG[5, 1] == 91.63


def test_pairs_are_uniform_in_range_and_prefix_stable():
    big = sample_pairs(2500, TABLE_I, seed=7)
    lo, hi = np.tile(TABLE_I[:, 0], 2), np.tile(TABLE_I[:, 1], 2)
    assert np.all(big >= lo) and np.all(big <= hi)
    np.testing.assert_array_equal(sample_pairs(100, TABLE_I, seed=7), big[:100])
    np.testing.assert_array_equal(sample_pairs(700, TABLE_I, seed=7, start=BLOCK - 200), big[BLOCK - 200 : BLOCK + 500])
    assert not np.array_equal(sample_pairs(10, TABLE_I, seed=8), big[:10])
    assert not np.array_equal(sample_pairs(10, TABLE_I, seed=7, split="eval"), big[:10])


def test_step_schedule_covers_both_ends():
    traj, t = step_schedule(np.array([2, 1]))
    np.testing.assert_array_equal(traj, [0, 0, 0, 1, 1])
    np.testing.assert_allclose(t, [0, 0.5, 1, 0, 1])


def test_step_counts_follow_the_motion_bound():
    reach = np.array([1.0, 0.5])
    c1 = np.zeros((3, 2))
    c2 = np.array([[0.1, 0.0], [0.0, 0.1], [0.1, 0.1]])
    n = step_counts(c1, c2, reach, max_move=0.01)
    np.testing.assert_array_equal(n, [10, 5, 15])


def test_an_empty_or_unbounded_range_is_named_not_numpy_s_error():
    import pytest

    ranges = TABLE_I.copy()
    ranges[3] = [-0.05, -0.07]  # what narrowing Table I to an arm with J4 in [-176, -4] deg would give
    with pytest.raises(ValueError, match=r"sampling range of J3 \[-0\.05, -0\.07\] rad is empty or unbounded"):
        sample_pairs(5, ranges, seed=0)
    ranges[3] = [-np.inf, np.inf]  # a continuous joint with no range given
    with pytest.raises(ValueError, match=r"J3 \[-inf, inf\] rad is empty or unbounded"):
        sample_pairs(5, ranges, seed=0)
