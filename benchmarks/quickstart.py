"""The no-argument ``python train.py`` as a new user runs it: wall time from nothing and the final score, per seed.

    python benchmarks/quickstart.py --seeds 0 1 2 --out benchmarks/results/quickstart-cpu.json

Each seed runs in a fresh process with an empty Minari datasets folder and an empty log folder, so the dataset is
generated, the dynamics fitted and the policy trained exactly as on a fresh clone (installation excepted). Seed 0 is
the plain ``python train.py``; other seeds add ``--seed S``. The goal it checks: a normalised score of at least 40 on
every seed and at least 50 on their mean, within 10 minutes each on this 2-core machine.

On a machine that also runs something long (a study in the background), ``--pause PATTERN`` stops the processes
whose command line matches PATTERN (``pgrep -f``) with SIGSTOP while each seed runs and resumes them with SIGCONT
afterwards (also on an error or Ctrl-C), so the wall times are those of a quiet machine; the JSON records it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:  # `python benchmarks/quickstart.py` from a checkout that is not pip-installed
    sys.path.insert(0, str(REPO))

from benchmarks.machine import cpu_model, git_commit  # noqa: E402

SCORE_LINE = re.compile(r"Final normalised score of \S+ after (\d+) steps: (-?[\d.]+) ± ([\d.]+)")
GOAL_MEAN, GOAL_EVERY_SEED, GOAL_MINUTES = 50.0, 40.0, 10.0


def run_seed(seed: int, extra: list[str], keep: Path | None) -> dict:
    work = Path(tempfile.mkdtemp(prefix=f"quickstart-s{seed}-", dir=keep))
    env = {**os.environ, "MINARI_DATASETS_PATH": str(work / "datasets"), "PYTHONUNBUFFERED": "1"}
    argv = [sys.executable, str(REPO / "train.py")] + ([] if seed == 0 and not extra else ["--seed", str(seed), *extra])
    start = time.perf_counter()
    # Run from the empty folder: the zoo's logs/ lands there, as it does in a user's fresh clone.
    process = subprocess.run(argv, cwd=work, env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - start
    output = process.stdout + process.stderr
    (work / "output.txt").write_text(output)
    match = SCORE_LINE.search(output)
    return {
        "seed": seed,
        "argv": argv[1:],
        "returncode": process.returncode,
        "wall_s": wall,
        "steps": int(match.group(1)) if match else None,
        "score": float(match.group(2)) if match else None,
        "stderr_of_score": float(match.group(3)) if match else None,
        "output": str(work / "output.txt"),
        "printed_paths": [
            line for line in output.splitlines() if line.strip().startswith(("Model:", "Learning curves:", "Run folder:"))
        ],
    }


def _ancestors() -> set[int]:
    """This process and every process above it (a wrapper's command line may contain the pattern too)."""
    pids, pid = set(), os.getpid()
    while pid > 1 and pid not in pids:
        pids.add(pid)
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            break
        pid = int(stat.rsplit(")", 1)[1].split()[1])  # the field after the state: the parent's PID
    return pids


@contextlib.contextmanager
def paused(pattern: str | None) -> Iterator[list[int]]:
    """
    SIGSTOP this user's processes matching ``pattern`` (``pgrep -f``; never this process or its ancestors) for the
    block, then SIGCONT them, also when the block raises or the benchmark gets SIGTERM.
    """
    if not pattern:
        yield []
        return
    found = subprocess.run(["pgrep", "-u", str(os.getuid()), "-f", pattern], capture_output=True, text=True, check=False)
    pids = [int(pid) for pid in found.stdout.split() if int(pid) not in _ancestors()]
    stopped: list[int] = []

    def on_sigterm(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)  # runs the finally below: nothing is left stopped

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        for pid in pids:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGSTOP)
                stopped.append(pid)
        yield stopped
    finally:
        for pid in stopped:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGCONT)
        signal.signal(signal.SIGTERM, previous)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more train.py arguments (tuning)")
    parser.add_argument("--keep", default=None, help="folder for the runs' files (default: a temporary folder)")
    parser.add_argument("--out", default=None, help="write the results here (JSON)")
    parser.add_argument("--pause", default=None, metavar="PATTERN", help="SIGSTOP matching processes during each seed")
    parser.add_argument("--note", default=None, help="a remark for the JSON (e.g. what else ran on the machine)")
    args = parser.parse_args()
    keep = Path(args.keep) if args.keep else None
    if keep:
        keep.mkdir(parents=True, exist_ok=True)
    results = []
    for seed in args.seeds:
        with paused(args.pause) as stopped:
            result = run_seed(seed, args.extra, keep)
        result["paused_pids"] = stopped
        results.append(result)
        print(
            f"seed {seed}: score {result['score']} ± {result['stderr_of_score']} in {result['wall_s'] / 60:.1f} min "
            f"(exit {result['returncode']}; output {result['output']})",
            flush=True,
        )
    ok = all(r["score"] is not None and r["wall_s"] <= GOAL_MINUTES * 60 for r in results)
    ok = ok and all(r["score"] >= GOAL_EVERY_SEED for r in results)
    ok = ok and sum(r["score"] for r in results) / len(results) >= GOAL_MEAN
    summary = {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
        "cpu": cpu_model(),
        "results": results,
        "goal_met": ok,
        "date": time.strftime("%Y-%m-%d"),
        "commit": git_commit(),
        "paused": args.pause,
        "note": args.note,
    }
    print(
        f"goal (every seed >= {GOAL_EVERY_SEED}, mean >= {GOAL_MEAN}, each within {GOAL_MINUTES:.0f} min): "
        f"{'met' if ok else 'NOT met'}"
    )
    if args.out:
        Path(args.out).write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
