"""One training step, checked against the same step written out by hand (:mod:`tests.by_hand`).

The buffer is filled by real collection on two copies of a toy env, one whose episodes end by
termination and one whose episodes end by truncation, so every batch holds both kinds of end, and
neighbour sets that change between the current and the next state. The optimiser is plain SGD
without gradient clipping, so that one step of each network is predictable exactly.
"""

import pytest

from tests.by_hand import check_one_train_step, collect, perturb_targets

ONE_TEAM = (("agent", 4, 2, 1),)


@pytest.mark.parametrize("k", [2, 1, 0, None])
def test_one_train_step_equals_the_step_by_hand(k):
    model = collect(ONE_TEAM, k)
    perturb_targets(model)
    check_one_train_step(model, ONE_TEAM, k)
