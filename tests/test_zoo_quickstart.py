"""The README's main job, ``python -m zoo.quickstart``, on a tiny budget."""

import re

import pytest

from sb3_maddpgk import MADDPGK
from zoo import quickstart

FINAL = re.compile(
    r"after (\d+) steps on (\w+) .*team return (-?[\d.]+) \+- [\d.]+ \(no-op (-?[\d.]+), random (-?[\d.]+), "
    r"reference (-?[\d.]+): (-?\d+)% of the gap from no-op to the reference closed\); model saved to (\S+)\.zip$"
)


def _run(argv, capsys):
    quickstart.main(argv)
    text = capsys.readouterr().out
    noop = re.search(r"no-op \(every agent idle\) team return (-?[\d.]+)", text)
    random = re.search(r"random policy team return (-?[\d.]+)", text)
    reference = re.search(r"hand-coded reference team return (-?[\d.]+)", text)
    final = FINAL.search(text.strip().splitlines()[-1])
    assert noop and random and reference and final, text
    # The last line repeats the three baselines it printed first, measured on the same evaluation seeds.
    assert final.group(4, 5, 6) == (noop.group(1), random.group(1), reference.group(1))
    mean, noop_mean, reference_mean = (float(final.group(i)) for i in (3, 4, 6))
    assert (
        int(final.group(7)) == round(100 * (mean - noop_mean) / (reference_mean - noop_mean))
        or abs(mean - noop_mean) < 0.2
    )  # the printed returns are rounded; near no-op the rounding can move the percentage
    return text, final


def test_quickstart_trains_saves_and_scores_against_no_op_random_and_reference(tmp_path, capsys):
    out = tmp_path / "model"
    text, final = _run(["--backend", "mpe2", "--timesteps", "300", "--eval-episodes", "2", "--out", str(out)], capsys)
    assert final.group(2) == "mpe2" and final.group(8) == str(out)
    model = MADDPGK.load(f"{out}.zip")
    assert model.num_timesteps == 300 and model.k == 2
    assert float(final.group(6)) > float(final.group(4))  # the reference beats doing nothing


@pytest.mark.slow
def test_quickstart_on_jaxmarl_trains_several_copies(tmp_path, capsys):
    if not quickstart.jaxmarl_available():  # not importorskip: JaxMARL's import replaces sys.stdout, which capsys holds
        pytest.skip("JaxMARL is not installed")
    out = tmp_path / "model"
    _, final = _run(["--n-envs", "4", "--timesteps", "400", "--eval-episodes", "2", "--out", str(out)], capsys)
    assert final.group(2) == "jaxmarl"  # the default where JaxMARL is installed
    model = MADDPGK.load(f"{out}.zip")
    assert model.num_timesteps == 400 and model.n_envs == 4


def test_without_jaxmarl_the_default_is_mpe2_and_asking_for_jaxmarl_says_how_to_install(monkeypatch, capsys):
    monkeypatch.setattr(quickstart, "jaxmarl_available", lambda: False)
    assert quickstart.choose_backend(None) == "mpe2"
    assert 'pip install "sb3-maddpgk[jaxmarl]"' in capsys.readouterr().out
    assert quickstart.choose_backend("mpe2") == "mpe2"
    assert capsys.readouterr().out == ""
    with pytest.raises(SystemExit, match=r'pip install "sb3-maddpgk\[jaxmarl\]".*--backend mpe2'):
        quickstart.choose_backend("jaxmarl")
