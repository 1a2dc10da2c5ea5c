"""Where the test suite's time goes: its tests' wall time split into JAX's tracing, lowering to
StableHLO and XLA's compilation, per test file and for the slowest tests.

Run the suite with `JAXPARTICLES_TEST_TIMES=DIR` (`tests/conftest.py` then writes one JSON line
per test into `DIR/<xdist worker>.jsonl`), then summarise it:

    JAXPARTICLES_TEST_TIMES=/tmp/times python -m pytest -q -n 2
    python benchmarks/test_times.py /tmp/times --slowest 30

The times are per test, summed over both workers (worker-seconds); with `-n 2` the suite's wall
time is about half their total. What is not tracing, lowering or compilation is running
compiled programs and Python. JAX reports a nested program's tracing inside its caller's, so
the tracing column may count some time twice.

Each compilation's time is recorded too (`programs`: the program's name and its seconds), and
summarised by size: how many programs compiled in under 0.05 s, 0.05-0.2 s, ..., and their total.
So is each worker's peak memory (`peak_rss_mib`), printed per worker.
"""

import argparse
import collections
import json
import pathlib

COLUMNS = ("wall", "trace", "lower", "compile")


def load(directory):
    """The rows of every worker's file in `directory`: dicts with the test's id, its times and
    the worker (the file's name)."""
    return [{**json.loads(line), "worker": path.stem}
            for path in sorted(pathlib.Path(directory).glob("*.jsonl")) for line in open(path)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("directory", help="the JAXPARTICLES_TEST_TIMES directory of one run")
    ap.add_argument("--slowest", type=int, default=20, help="how many of the slowest tests to list")
    args = ap.parse_args(argv)
    rows = load(args.directory)
    total = lambda rs, k: sum(r[k] for r in rs)
    wall = total(rows, "wall")
    print(f"{len(rows)} tests, {wall:.0f} worker-seconds: "
          + ", ".join(f"{k} {total(rows, k):.0f} s ({100 * total(rows, k) / wall:.0f} %)" for k in COLUMNS[1:])
          + f", {total(rows, 'compiles')} compilations\n")
    peaks = collections.defaultdict(float)
    for r in rows:
        peaks[r["worker"]] = max(peaks[r["worker"]], r.get("peak_rss_mib", 0.0))
    if any(peaks.values()):
        print("peak memory: " + ", ".join(f"{w} {mib / 1024:.2f} GiB" for w, mib in peaks.items()) + "\n")
    by_file = collections.defaultdict(list)
    for r in rows:
        by_file[r["test"].split("::")[0]].append(r)
    print(f"{'file':<40} {'tests':>5} " + " ".join(f"{k + ' (s)':>11}" for k in COLUMNS) + f" {'compiles':>9}")
    for name, rs in sorted(by_file.items(), key=lambda kv: -total(kv[1], "wall")):
        print(f"{name:<40} {len(rs):>5} " + " ".join(f"{total(rs, k):>11.1f}" for k in COLUMNS)
              + f" {total(rs, 'compiles'):>9}")
    programs = [seconds for r in rows for _, seconds in r.get("programs", [])]
    if programs:
        print(f"\n{'compilations taking (s)':<26} {'programs':>9} {'total (s)':>10} {'share':>6}")
        bounds = (0.0, 0.05, 0.2, 1.0, 5.0, 20.0, float("inf"))
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            inside = [t for t in programs if lo <= t < hi]
            print(f"{f'{lo:g} - {hi:g}':<26} {len(inside):>9} {sum(inside):>10.1f} {100 * sum(inside) / sum(programs):>5.0f} %")
    print(f"\nslowest {args.slowest} tests: " + " ".join(f"{k + ' (s)':>11}" for k in COLUMNS) + f" {'compiles':>9}")
    for r in sorted(rows, key=lambda r: -r["wall"])[: args.slowest]:
        print(" ".join(f"{r[k]:>11.1f}" for k in COLUMNS) + f" {r['compiles']:>9}  {r['test']}")


if __name__ == "__main__":
    main()
