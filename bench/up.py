"""`zee up` start-up time: from the command to "ready" (extractor, commander and HAL alive), in fresh processes.

    python bench/up.py --trials 5 --baseline /path/to/another/checkout

Each trial starts ``python -m zee.cli up`` on a free port (its own credentials, catalogs and logs in a temporary
home), waits for its "is ready" line, then stops it with SIGINT. With ``--baseline`` (a source tree, e.g. the main
branch exported with ``git archive``), trials alternate between this tree and that one, so that both see the same
load; the medians and their difference are reported. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._load import MachineLoad
from zee import bus
from zee.lifecycle import stop

ROOT = Path(__file__).resolve().parents[1]


def start_up(tree: Path, home: Path, timeout: float) -> float:
    """Seconds from starting `zee up` in ``tree`` to its "ready" line."""
    env = {**os.environ, "PYTHONPATH": str(tree), "ZEE_CONFIG_DIR": str(home / "config"),
           "XDG_DATA_HOME": str(home / "data"), "XDG_STATE_HOME": str(home / "state"),
           "ZEE_STATE_DIR": str(home / "journal"), "PYTHONUNBUFFERED": "1"}
    start = time.monotonic()
    up = subprocess.Popen([sys.executable, "-m", "zee.cli", "up", "--port", str(bus.free_port())], cwd=tree,
                          env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        assert up.stderr is not None
        for line in up.stderr:
            if "is ready" in line:
                return time.monotonic() - start
            if time.monotonic() - start > timeout:
                break
        raise RuntimeError(f"{tree}: zee up not ready (exit code {up.poll()})")
    finally:
        stop(up, signal.SIGINT, 20.0)  # as a user stops it: Ctrl-C, then a kill if it hangs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=5)
    p.add_argument("--baseline", type=Path, help="another source tree to alternate with")
    p.add_argument("--timeout", type=float, default=120.0)
    args = p.parse_args()
    load = MachineLoad()
    trees = {"this": ROOT, **({"baseline": args.baseline.resolve()} if args.baseline else {})}
    times: dict[str, list[float]] = {name: [] for name in trees}
    with tempfile.TemporaryDirectory(prefix="zee-bench-up-") as tmp:
        for trial in range(args.trials):
            for name, tree in trees.items():
                seconds = start_up(tree, Path(tmp) / name, args.timeout)  # one home per tree, reused
                times[name].append(seconds)
                print(f"trial {trial + 1}: {name} ready after {seconds:.2f} s", file=sys.stderr)
    medians = {name: round(statistics.median(t), 3) for name, t in times.items()}
    out: dict[str, object] = {"trials": args.trials, "ready_s": {n: [round(x, 3) for x in t] for n, t in times.items()},
                              "median_s": medians, **load.report()}
    if args.baseline:
        out["median_difference_s"] = round(medians["this"] - medians["baseline"], 3)
    print(load.describe(), file=sys.stderr)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
