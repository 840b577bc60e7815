"""The update, throughput and VMAS figures on a CUDA GPU.

    python -m zoo.benchmark gpu

Runs, with ``--device cuda``, the benchmarks that take a device and writes their CSV and PNG as
``docs/benchmarks/gpu_<name>.{csv,png}``; the machine line names the GPU. Compare them only with CPU
figures measured on the same machine. Without a GPU it stops before doing
any work.
"""

from __future__ import annotations

import argparse
import importlib

from zoo.benchmark.common import BENCHMARK_DIR

# name -> arguments besides --device and --out: short runs of each figure
RUNS = {
    "update": ["--obs", "full", "bounded", "--agents", "3", "12", "48", "--repeats", "5"],
    "throughput": ["--agents", "3", "24", "--repeats", "5"],
    "vmas": ["--repeats", "5"],
}


def main(argv: list[str] | None = None) -> None:
    import torch as th

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda", help="the CUDA device to measure on")
    parser.add_argument("--only", nargs="+", choices=list(RUNS), default=list(RUNS))
    parser.add_argument("--out-dir", default=BENCHMARK_DIR, help="writes OUT_DIR/gpu_<name>.{csv,png}")
    args = parser.parse_args(argv)
    if th.device(args.device).type != "cuda":
        parser.error(f"--device {args.device!r}: this benchmark measures a CUDA device, e.g. 'cuda' or 'cuda:1'")
    if not th.cuda.is_available():
        parser.error(
            f"torch {th.__version__} sees no CUDA GPU here: run this on a machine with one (the CPU figures are "
            "python -m zoo.benchmark update / throughput / vmas)"
        )
    print(f"device: {th.cuda.get_device_name(th.device(args.device))}")
    for name in args.only:
        print(f"\n== {name}", flush=True)
        module = importlib.import_module(f"zoo.benchmark.{name}")
        module.main([*RUNS[name], "--device", args.device, "--out", f"{args.out_dir}/gpu_{name}"])


if __name__ == "__main__":
    main()
