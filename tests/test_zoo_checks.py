import numpy as np
import pytest

from sb3_maddpgk.common.checks import check_int
from zoo.checks import check_ints


def test_check_int_takes_integers_and_refuses_bools_floats_and_small_values():
    assert check_int("jobs", 3) == 3
    assert type(check_int("jobs", np.int64(3))) is int
    assert check_int("exp_id", 0, 0) == 0
    assert check_int("ncols", None, allow_none=True) is None
    with pytest.raises(ValueError, match="jobs must be an integer >= 1, got True"):
        check_int("jobs", True)
    with pytest.raises(ValueError, match=r"max_frames must be an integer >= 1, got 2\.5"):
        check_int("max_frames", 2.5)
    with pytest.raises(ValueError, match="exp_id must be an integer >= 0, got -1"):
        check_int("exp_id", -1, 0)
    with pytest.raises(ValueError, match="threads must be an integer >= 1 or None, got 0"):
        check_int("threads", 0, allow_none=True)
    with pytest.raises(ValueError, match="jobs must be an integer >= 1, got None"):
        check_int("jobs", None)


def test_check_ints_wants_a_non_empty_list_of_distinct_integers():
    assert check_ints("seeds", (0, 2, np.int64(1))) == [0, 2, 1]
    with pytest.raises(ValueError, match="seeds must be a non-empty list of integers, got '012'"):
        check_ints("seeds", "012")
    with pytest.raises(ValueError, match=r"seeds must be a non-empty list of integers, got \[\]"):
        check_ints("seeds", [])
    with pytest.raises(ValueError, match=r"sizes must be integers >= 2, got 1 in \[3, 1\]"):
        check_ints("sizes", [3, 1], 2)
    with pytest.raises(ValueError, match=r"seeds must be integers >= 0, got False in \[0, False\]"):
        check_ints("seeds", [0, False])
    with pytest.raises(ValueError, match=r"seeds repeats a value: \[1, 1\]"):
        check_ints("seeds", [1, 1])
