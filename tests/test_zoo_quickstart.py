"""The README's main job, ``python -m zoo.quickstart``, on a tiny budget."""

import re

from sb3_maddpgk import MADDPGK
from zoo import quickstart


def test_quickstart_trains_saves_and_scores_against_no_op_and_random(tmp_path, capsys):
    out = tmp_path / "model"
    quickstart.main(["--timesteps", "300", "--eval-episodes", "2", "--out", str(out)])
    text = capsys.readouterr().out
    noop = re.search(r"no-op \(every agent idle\) team return (-?[\d.]+)", text)
    random = re.search(r"random policy team return (-?[\d.]+)", text)
    final = re.search(r"team return (-?[\d.]+) \+- [\d.]+ \(no-op (-?[\d.]+), random (-?[\d.]+)\)", text)
    assert noop and random and final, text
    # The last line repeats the two baselines it printed first, measured on the same evaluation seeds.
    assert (final.group(2), final.group(3)) == (noop.group(1), random.group(1))
    model = MADDPGK.load(f"{out}.zip")
    assert model.num_timesteps == 300 and model.k == 2
