"""Saves killed with SIGKILL: is the target still a whole file, of the model before or after?

    python -m zoo.benchmark kill_save --trials 50
    python -m zoo.benchmark kill_save --trials 50 --plain    # SB3's own save, in place: the figure before

Two versions, A and B, of a MADDPG-K model on simple_spread N=3 (seeds 0 and 1: other weights, so other actions on
fixed observations) and of its replay buffer (``--buffer-size`` transitions of random numbers, a different draw
for each) are written to a work folder, and the targets ``model.zip`` and ``buffer.pkl`` start as A. Each trial
starts a child process that loads the version a target does not hold and saves it over that target, the model on
even trials and the buffer on odd ones, and kills the child with SIGKILL a delay after it starts saving, drawn
uniformly over the measured duration of that save (``--seed``). Then both targets must load (``MADDPGK.load``,
``load_replay_buffer``) and hold the version before the trial or the one written: the model predicts its actions
on the fixed observations, the buffer holds its transitions. A kill that came before the child said it had saved
landed mid-save.

The atomic save (``MADDPGK.save``, ``save_replay_buffer``) writes a temporary file and renames it: a kill leaves
that temporary behind (``.model.zip.<random>.tmp``), which a later save of the target removes once no writer holds
it and it has not changed for a minute; the ones still there at the end are counted, then removed. ``--plain``
calls SB3's ``BaseAlgorithm.save`` and ``OffPolicyAlgorithm.save_replay_buffer`` instead, which write the target in
place. Writes ``docs/benchmarks/kill_save.csv`` (``kill_save-plain.csv`` with ``--plain``), one row per trial, and
exits with status 1 if any trial failed.
"""

from __future__ import annotations

import argparse
import hashlib
import multiprocessing
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from sb3_maddpgk.common.save_util import STALE_AFTER_S
from zoo.benchmark.common import BENCHMARK_DIR, machine_line, set_single_thread
from zoo.tables import markdown_table, write_csv

TARGETS = {"model": "model.zip", "buffer": "buffer.pkl"}
"""What each trial rewrites, in turn, and its file in the work folder."""
VERSIONS = ("A", "B")
N_AGENTS = 3
N_OBSERVATIONS = 64
"""Fixed observations on which a model's actions tell the versions apart."""
TIMED_SAVES = 3
"""Saves timed, per target, before the kills: the delays are drawn over their median."""
START_TIMEOUT_S = 300.0
"""How long a child may take to start saving, or to save, before it is counted as failed."""


def save_functions(plain: bool):
    """``(save model, save buffer)``, each ``f(model, path)``: MADDPG-K's atomic ones, or SB3's own (``plain``)."""
    if plain:
        from stable_baselines3.common.base_class import BaseAlgorithm
        from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

        return BaseAlgorithm.save, OffPolicyAlgorithm.save_replay_buffer
    from sb3_maddpgk import MADDPGK

    return MADDPGK.save, MADDPGK.save_replay_buffer


def fill_buffer(buffer, seed: int) -> None:
    """Fill every row of ``buffer`` with random numbers drawn with ``seed`` and mark it full."""
    rng = np.random.default_rng(seed)
    for array in buffer.storage.values():
        if array.dtype.kind == "f":
            array[...] = rng.standard_normal(array.shape, dtype=np.float32)
        else:
            array[...] = rng.integers(0, N_AGENTS, array.shape, dtype=array.dtype)
    buffer.pos, buffer.full = 0, True


def buffer_fingerprint(buffer) -> str:
    """A digest of the buffer's arrays and position: equal digests, equal buffers."""
    digest = hashlib.blake2b(digest_size=16)
    digest.update(f"{buffer.pos} {buffer.full}".encode())
    for name, array in buffer.storage.items():
        digest.update(name.encode())
        digest.update(np.ascontiguousarray(array).data)
    return digest.hexdigest()


def prepare(work: Path, buffer_size: int) -> dict:
    """Write versions A and B to ``work`` and copy A to the targets; return what the checks compare against."""
    from sb3_maddpgk import MADDPGK
    from wrappers import make_mpe_env

    env = make_mpe_env("simple_spread_v4", N=N_AGENTS, seed=0)
    observations = np.random.default_rng(0).standard_normal((N_OBSERVATIONS, *env.observation_space.shape))
    observations = observations.astype(np.float32)
    actions, fingerprints = {}, {}
    models = {}
    for seed, version in enumerate(VERSIONS):
        model = MADDPGK("MlpPolicy", env, buffer_size=buffer_size, seed=seed, device="cpu")
        fill_buffer(model.replay_buffer, seed)
        model.save(work / f"{version}.zip")
        model.save_replay_buffer(work / f"{version}.pkl")
        actions[version] = model.predict(observations, deterministic=True)[0]
        fingerprints[version] = buffer_fingerprint(model.replay_buffer)
        models[version] = model
    if np.array_equal(actions["A"], actions["B"]):
        raise RuntimeError("Versions A and B predict the same actions on the fixed observations: no kill could show")
    for file in TARGETS.values():
        shutil.copyfile(work / f"A{Path(file).suffix}", work / file)
    env.close()
    # Write back what was just written, so that the saves timed next do not pay for it in their fsync.
    os.sync()
    return {
        "observations": observations,
        "actions": actions,
        "fingerprints": fingerprints,
        "checker": models["A"],
        "bytes": {name: (work / file).stat().st_size for name, file in TARGETS.items()},
    }


def rewrite(target: str, source: str, path: str, plain: bool, conn) -> None:
    """The child: load ``source`` (a model, and its buffer where ``target`` is the buffer), send ``saving``, save
    it to ``path``, send ``saved <seconds>``, then wait to be killed.

    :param conn: the sending end of a ``multiprocessing`` pipe (one short message is one write: a kill cannot
        tear it)
    """
    set_single_thread()
    from sb3_maddpgk import MADDPGK

    model = MADDPGK.load(f"{source}.zip", device="cpu")
    save_model, save_buffer = save_functions(plain)
    if target == "buffer":
        model.load_replay_buffer(f"{source}.pkl")
    conn.send_bytes(b"saving")
    start = time.perf_counter()
    (save_buffer if target == "buffer" else save_model)(model, path)
    conn.send_bytes(f"saved {time.perf_counter() - start:.6f}".encode())
    time.sleep(START_TIMEOUT_S)


def held_version(target: str, path: Path, reference: dict) -> tuple[str | None, str]:
    """Which version the file at ``path`` holds (``None`` if neither), and the error if it does not load."""
    from sb3_maddpgk import MADDPGK

    try:
        if target == "model":
            model = MADDPGK.load(path, device="cpu")
            actions = model.predict(reference["observations"], deterministic=True)[0]
            found = [v for v in VERSIONS if np.array_equal(actions, reference["actions"][v])]
        else:
            checker = reference["checker"]
            checker.load_replay_buffer(path)
            fingerprint = buffer_fingerprint(checker.replay_buffer)
            found = [v for v in VERSIONS if fingerprint == reference["fingerprints"][v]]
    except Exception as error:  # a torn file fails in zipfile, torch or pickle, each with its own errors
        return None, f"{type(error).__name__}: {error}"[:200]
    return (found[0], "") if found else (None, "loads, but holds neither version")


def child_processes():
    """A ``forkserver`` context whose server has imported torch and sb3-maddpgk: each child is a fork of it, a
    process of its own that starts in milliseconds rather than the seconds importing torch takes."""
    context = multiprocessing.get_context("forkserver")
    # torch._dynamo: loading a model imports it, which takes seconds.
    context.set_forkserver_preload(["torch._dynamo", "sb3_maddpgk", "zoo.benchmark.kill_save"])
    return context


def start_saving(context, target: str, source: Path, path: Path, plain: bool):
    """Start a child that saves ``source`` over ``path`` (:func:`rewrite`); return it and the receiving end of
    its pipe once it says ``saving``.

    :raises RuntimeError: if the child stopped before it started saving (its traceback is on stderr)
    """
    receive, send = context.Pipe(duplex=False)
    child = context.Process(target=rewrite, args=(target, str(source), str(path), plain, send), daemon=True)
    child.start()
    send.close()
    if _receive(receive) != "saving":
        stop(child, receive)
        raise RuntimeError(f"The child stopped before saving (exit code {child.exitcode}; traceback above)")
    return child, receive


def _receive(receive, timeout: float = START_TIMEOUT_S) -> str:
    """The child's next message, or ``""`` if it sends none within ``timeout`` seconds or has closed the pipe."""
    try:
        return receive.recv_bytes().decode() if receive.poll(timeout) else ""
    except EOFError:
        return ""


def stop(child, receive) -> list[str]:
    """SIGKILL the child; return the messages it sent that had not been received."""
    child.kill()
    child.join()
    messages = []
    while message := _receive(receive, timeout=0):
        messages.append(message)
    receive.close()
    return messages


def time_save(context, target: str, source: Path, path: Path, plain: bool) -> float:
    """Seconds a child takes to save ``source`` to ``path``, as it measures them."""
    child, receive = start_saving(context, target, source, path, plain)
    message = _receive(receive)
    stop(child, receive)
    if not message.startswith("saved "):
        raise RuntimeError(f"The child did not finish its save (exit code {child.exitcode}; traceback above)")
    return float(message.split()[1])


def kill_during_save(context, target: str, source: Path, path: Path, delay: float, plain: bool) -> bool:
    """Start a child that saves ``source`` over ``path``, SIGKILL it ``delay`` seconds after it starts saving.

    :return: whether the kill landed mid-save (before the child said it had saved)
    """
    child, receive = start_saving(context, target, source, path, plain)
    time.sleep(delay)
    return not any(message.startswith("saved") for message in stop(child, receive))


def run_trials(
    work: Path,
    trials: int,
    seed: int,
    plain: bool,
    buffer_size: int,
    timed_saves: int = TIMED_SAVES,
    verbose: bool = False,
) -> tuple[list[dict], dict]:
    """Prepare ``work``, time ``timed_saves`` saves of each target and run ``trials`` kills; return the per-trial
    rows, and what :func:`prepare` made with the median save seconds (``save_s``) and the temporaries' counts."""
    from sb3_maddpgk.common.save_util import remove_stale_temporaries, temporaries_of

    reference = prepare(work, buffer_size)
    context = child_processes()
    # The save as a child does it (cold, in its own process), timed by the child: the delays are drawn over this.
    reference["save_s"] = {
        name: statistics.median(
            time_save(context, name, work / "B", work / f"timing-{file}", plain) for _ in range(timed_saves)
        )
        for name, file in TARGETS.items()
    }
    for file in TARGETS.values():
        (work / f"timing-{file}").unlink()
    rng = np.random.default_rng(seed)
    holds = {name: "A" for name in TARGETS}
    seen: set[Path] = set()
    rows = []
    for trial in range(trials):
        target = list(TARGETS)[trial % len(TARGETS)]
        path = work / TARGETS[target]
        before = holds[target]  # None where a kill left a file that does not load (SB3's plain save)
        writing = "A" if before == "B" else "B"
        delay = float(rng.uniform(0.0, reference["save_s"][target]))
        error = ""
        try:
            mid_save = kill_during_save(context, target, work / writing, path, delay, plain)
        except RuntimeError as child_error:
            mid_save, error = None, str(child_error)[-300:]
        found, load_error = held_version(target, path, reference)
        temporaries = set(temporaries_of(path))
        new = temporaries - seen
        seen |= temporaries
        # The other target was not written: it must still hold what it held.
        other = next(name for name in TARGETS if name != target)
        other_found, other_error = held_version(other, work / TARGETS[other], reference)
        ok = not error and found is not None and found in (before, writing) and other_found == holds[other]
        holds[target] = found
        rows.append(
            {
                "trial": trial,
                "target": target,
                "save": "plain" if plain else "atomic",
                "delay_s": round(delay, 6),
                "save_s": round(reference["save_s"][target], 6),
                "mid_save": mid_save,
                "loads": found is not None,
                "holds": "" if found is None else {before: "before", writing: "after"}[found],
                "temporaries": len(temporaries),
                "new_temporaries": len(new),
                "ok": ok,
                "error": error or load_error or (other_error and f"{other}: {other_error}"),
            }
        )
        if verbose:
            row = rows[-1]
            print(
                f"trial {trial:3d} {target:6s} kill at {delay * 1e3:7.2f} ms of {row['save_s'] * 1e3:7.2f}: "
                f"{'mid-save' if mid_save else 'after save'}, holds {row['holds'] or 'nothing'}"
                f"{'' if ok else ' FAILED ' + row['error']}",
                flush=True,
            )
    left = {name: temporaries_of(work / file) for name, file in TARGETS.items()}
    for file in TARGETS.values():
        # Every child is dead, so nothing holds a temporary: all of them go, whatever their age.
        remove_stale_temporaries(work / file, min_age_s=0)
    reference["temporaries_seen"] = len(seen)
    reference["temporaries_at_end"] = {name: len(paths) for name, paths in left.items()}
    return rows, reference


def summarize(rows: list[dict]) -> list[dict]:
    """One line per target and one for all: kills, mid-save, loadable and old-or-new, before/after, temporary
    files the kills left, failures."""
    lines = []
    for name in (*TARGETS, "all"):
        mine = [row for row in rows if name in ("all", row["target"])]
        lines.append(
            {
                "target": name,
                "kills": len(mine),
                "mid_save": sum(bool(row["mid_save"]) for row in mine),
                "old_or_new": sum(row["ok"] for row in mine),
                "holds_before": sum(row["holds"] == "before" for row in mine),
                "holds_after": sum(row["holds"] == "after" for row in mine),
                "temporaries_left": sum(row["new_temporaries"] for row in mine),
                "failures": sum(not row["ok"] for row in mine),
            }
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=50, help="kills, the model's and the buffer's in turn")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kills' delays")
    parser.add_argument("--plain", action="store_true", help="SB3's own save, which writes the target in place")
    parser.add_argument("--buffer-size", type=int, default=300_000, help="transitions in the replay buffer")
    parser.add_argument("--dir", default=None, help="work folder (default: a new temporary one, removed after)")
    parser.add_argument("--out", default=None, help="CSV (default: docs/benchmarks/kill_save[-plain].csv)")
    parser.add_argument("--verbose", action="store_true", help="a line per trial")
    args = parser.parse_args(argv)
    if args.trials < 1:
        parser.error(f"--trials must be >= 1, got {args.trials}")
    if args.buffer_size < 1:
        parser.error(f"--buffer-size must be >= 1, got {args.buffer_size}")
    out = args.out or os.path.join(BENCHMARK_DIR, "kill_save-plain.csv" if args.plain else "kill_save.csv")
    set_single_thread()
    print(machine_line())
    work = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="kill_save-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        rows, reference = run_trials(work, args.trials, args.seed, args.plain, args.buffer_size, verbose=args.verbose)
    finally:
        if args.dir is None:
            shutil.rmtree(work, ignore_errors=True)
    how = (
        "plain: SB3's BaseAlgorithm.save / OffPolicyAlgorithm.save_replay_buffer, in place"
        if args.plain
        else "atomic: MADDPGK.save / save_replay_buffer, temporary file + fsync + os.replace"
    )
    sizes = ", ".join(
        f"{name} {reference['bytes'][name] / 2**20:.1f} MiB saved in {reference['save_s'][name] * 1e3:.1f} ms"
        for name in TARGETS
    )
    print(
        f"{how}; {sizes} (median of {TIMED_SAVES} saves by a child; kills drawn uniformly over that, seed {args.seed})"
    )
    print(markdown_table(summarize(rows)))
    if not args.plain:
        left = reference["temporaries_at_end"]
        print(
            f"temporary files left by kills: {reference['temporaries_seen']}; later saves removed all but the "
            f"{sum(left.values())} younger than {STALE_AFTER_S:.0f} s at the end (model {left['model']}, "
            f"buffer {left['buffer']}), removed then"
        )
    good = sum(row["ok"] for row in rows)
    print(
        f"{good} of {len(rows)} kills left a loadable file that predicts the old or new actions "
        "(a buffer: holds the old or new transitions)"
    )
    write_csv(out, rows)
    print(f"wrote {out}")
    return 0 if good == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
