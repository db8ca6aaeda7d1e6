"""Wall time of the command lines a user meets first, best of N fresh processes each.

    python benchmarks/cli_latency.py [--repeats 5]

Each command runs as its own ``python -m clbench ...`` process (imports included); the lower
bound printed beside them is a bare ``python -c pass`` measured in the same run.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

COMMANDS = {
    "clbench --help": ["--help"],
    "clbench list": ["list"],
    "unknown method": ["run", "--method", "nosuch", "--seq", "pendulum"],
    "unknown task": ["run", "--method", "pgpl", "--seq", "peg,nosuch"],
    "malformed --set": ["run", "--method", "pgpl", "--seq", "peg", "--set", "novalue"],
}


def best_of(argv: list[str], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run(argv, capture_output=True, check=False)
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    floor = best_of([sys.executable, "-c", "pass"], args.repeats)
    print(f"{'python -c pass':18s} {floor:6.3f} s (floor)")
    for label, argv in COMMANDS.items():
        t = best_of([sys.executable, "-m", "clbench", *argv], args.repeats)
        print(f"{label:18s} {t:6.3f} s  ({t / floor:4.1f} x floor)")


if __name__ == "__main__":
    main()
