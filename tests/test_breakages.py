"""``tests/breakages.py`` stays runnable: every breakage still finds the one place it changes."""

from tests.breakages import BREAKAGES, ROOT


def test_every_breakage_changes_exactly_one_place_of_the_library():
    assert len(BREAKAGES) == 20
    for breakage in BREAKAGES:
        text = (ROOT / breakage.path).read_text()
        assert text.count(breakage.old) == 1, breakage.what
        assert breakage.new != breakage.old, breakage.what
