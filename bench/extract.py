"""Extraction benchmark: zee's deterministic search against the reference framework's random sampling.

For every corpus hand and every bundled hand: wall time of a full extraction (model load included, best of
3) and its number of distance/collision queries, its searches spread over as many processes as `zee extract`
uses by default (the CPUs available: --workers; the SVH is timed with one too: svh_serial_s). In the same run,
a baseline that does what the reference framework does (in one process, as the reference does): random
configurations of all actuated joints (5000 within limits for tight pinches, 5000
with revolute limits lifted to a full turn for loose ones, 3000 for multi-pinches), checking tip–tip pairs
only with the same collision engine (coal through Pinocchio); like zee's, its loose pinches must bring the tips
closer than at the open pose (judged on its own in-limit samples). A baseline pinch zee lacks is "missed".

The wild corpus (real descriptions as checked out: xacro, packages, no SRDF; $ZEE_HANDS_WILD) is timed the
same way, model load and xacro expansion included, without the baseline; target: every wild hand <= 2 s.

Last line: one JSON object with svh_s, corpus_s, baseline_svh_s, missed_vs_baseline, wild_max_s, svh_serial_s,
workers and more; the *_cpu_s fields are the same timings in CPU seconds of this process and its workers
(steadier on a shared machine); cpus, loadavg_start and
loadavg_end say how busy the machine was; contact_resolution_m is the tip resolution pinch contacts are
bisected to (zee/extraction/pinch.py).
Usage: python bench/extract.py [--hands DIR] [--wild DIR] [--seed N] [--workers N]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from itertools import combinations
from pathlib import Path

import numpy as np
import pinocchio as pin

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._load import MachineLoad  # noqa: E402
from schemas import MultiPinchTight, PinchLoose, PinchTight  # noqa: E402
from zee.extraction.extract import Extraction, extract  # noqa: E402
from zee.extraction.pinch import CONTACT_RESOLUTION  # noqa: E402
from zee.extraction.workers import available_cpus  # noqa: E402
from zee.hands import bundled  # noqa: E402
from zee.model.hand import HandModel  # noqa: E402

sys.path.insert(0, str(ROOT / "tests"))
from wildhands import FILES as WILD_HANDS  # noqa: E402  (the wild hands as issue #12 names them: one table)

WILD_TARGET_S = 2.0
CORPUS_HANDS = ["schunk", "robotiq_2f_140", "robotiq_3f", "qbhand", "heri_II",
                "test_ee", "test_ee_spread", "two_finger", "two_finger_mimic"]
TIGHT_SAMPLES, LOOSE_SAMPLES, MULTI_SAMPLES = 5000, 5000, 3000


def baseline(hand: HandModel, rng: np.random.Generator) -> tuple[dict[str, set[tuple[str, ...]]], int, float]:
    """Pinches found by random sampling, as the reference framework finds them; its query count; and the
    seconds spent on the loose-pinch definition check (not part of the reference's own cost)."""
    geom = pin.GeometryModel()
    for obj in hand.geom.geometryObjects:
        geom.addGeometryObject(obj)
    tips = {f.name: f.geometries for f in hand.fingers if f.geometries}
    pair_of: list[tuple[str, str]] = []
    for a, b in combinations(sorted(tips), 2):
        for i in tips[a]:
            for j in tips[b]:
                geom.addCollisionPair(pin.CollisionPair(i, j))
                pair_of.append((a, b))
    data, geom_data = hand.model.createData(), pin.GeometryData(geom)
    lifted_lower = np.array([-math.pi if hand.joint[n].type != "prismatic" else hand.joint[n].lower
                             for n in hand.actuated])
    lifted_upper = np.array([math.pi if hand.joint[n].type != "prismatic" else hand.joint[n].upper
                             for n in hand.actuated])
    queries = 0

    in_limits: list[np.ndarray] = []

    def colliding(lower: np.ndarray, upper: np.ndarray, clamp: bool) -> set[tuple[str, str]]:
        nonlocal queries
        q_act = rng.uniform(lower, upper)
        q = hand.pin_configuration(hand.full_positions(q_act, clamp))
        if clamp:
            in_limits.append(q)
        pin.computeCollisions(hand.model, data, geom, geom_data, q, False)
        queries += len(pair_of)
        return {pair_of[k] for k, r in enumerate(geom_data.collisionResults) if r.isCollision()}

    def closest(pair: tuple[str, str], configurations: list[np.ndarray]) -> float:
        nonlocal queries
        ks = [k for k, p in enumerate(pair_of) if p == pair]
        best = math.inf
        for q in configurations:
            pin.updateGeometryPlacements(hand.model, data, geom, geom_data, q)
            best = min(best, *(pin.computeDistance(geom, geom_data, k).min_distance for k in ks))
            queries += len(ks)
        return best

    found: dict[str, set[tuple[str, ...]]] = {"pinch_tight": set(), "pinch_loose": set(), "multi_pinch_tight": set()}
    if not pair_of:
        return found, 0, 0.0
    for _ in range(TIGHT_SAMPLES):
        found["pinch_tight"] |= colliding(hand.lower, hand.upper, True)
    for _ in range(LOOSE_SAMPLES):
        found["pinch_loose"] |= colliding(lifted_lower, lifted_upper, False) - found["pinch_tight"]
    # The definition both sides use (DESIGN §3): a loose pinch also brings the tips closer than at the open
    # pose. The sampling judges that with its own in-limit samples.
    start = time.perf_counter()
    opened = [hand.pin_configuration(hand.full_positions(hand.open_q))]
    found["pinch_loose"] = {p for p in found["pinch_loose"] if closest(p, in_limits) < closest(p, opened)}
    check_s = time.perf_counter() - start
    for _ in range(MULTI_SAMPLES):
        fingers = {f for pair in colliding(hand.lower, hand.upper, True) for f in pair}
        if len(fingers) >= 3:
            found["multi_pinch_tight"].add(tuple(sorted(fingers)))
    return found, queries, check_s


def zee_pinches(actions: list) -> dict[str, set[tuple[str, ...]]]:
    return {
        "pinch_tight": {tuple(a.elements) for a in actions if isinstance(a, PinchTight)},
        "pinch_loose": {tuple(a.elements) for a in actions if isinstance(a, PinchLoose)},
        "multi_pinch_tight": {tuple(a.elements) for a in actions if isinstance(a, MultiPinchTight)},
    }


def timed(urdf: Path, srdf: Path | None, workers: int, repeat: int
          ) -> tuple[float, float, float, HandModel, Extraction]:
    """Best-of-`repeat` wall and CPU seconds (workers' included) of loading and extracting a hand, the load's
    share of the best run, and the last model and extraction."""
    best = best_cpu = load_s = math.inf
    for _ in range(repeat):
        start, cpu = time.perf_counter(), time.process_time()
        hand = HandModel(urdf, srdf)
        loaded = time.perf_counter()
        result = extract(hand, workers=workers)
        elapsed = time.perf_counter() - start
        best_cpu = min(best_cpu, time.process_time() - cpu + result.worker_cpu_s)
        if elapsed < best:
            best, load_s = elapsed, loaded - start
    return best, best_cpu, load_s, hand, result


def wild_rows(directory: Path, workers: int, repeat: int) -> dict[str, dict[str, object]]:
    """Best-of-`repeat` load + extraction time of every wild hand."""
    rows: dict[str, dict[str, object]] = {}
    for name, (urdf, srdf) in WILD_HANDS.items():
        best, best_cpu, load_s, hand, result = timed(directory / urdf, directory / srdf if srdf else None,
                                                     workers, repeat)
        rows[name] = {"zee_s": round(best, 4), "zee_cpu_s": round(best_cpu, 4), "load_s": round(load_s, 4),
                      "zee_queries": result.queries,
                      "actions": len(result.catalog.actions), "fingers": len(hand.fingers),
                      "actuated": len(hand.actuated), "outside": len(hand.outside),
                      "zee_pinches": {k: len(v) for k, v in zee_pinches(result.catalog.actions).items()}}
        print(f"wild:{name:23s} zee {best:7.3f} s (load {load_s:.3f} s, {result.queries:6d} queries)  "
              f"{len(hand.fingers)} fingers, {len(hand.actuated)} actuated, {len(hand.outside)} outside",
              file=sys.stderr)
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    default_hands = Path(os.environ.get("ZEE_HANDS", ROOT.parent / "shared" / "hands"))
    parser.add_argument("--hands", type=Path, default=default_hands, help="the hand corpus (default: $ZEE_HANDS)")
    default_wild = Path(os.environ.get("ZEE_HANDS_WILD", ROOT.parent / "shared" / "hands-wild"))
    parser.add_argument("--wild", type=Path, default=default_wild,
                        help="the wild corpus (default: $ZEE_HANDS_WILD); skipped when absent")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--workers", type=int, default=available_cpus(),
                        help="processes zee's searches are spread over, as `zee extract --jobs` (default: the CPUs "
                        "available); the SVH is also timed with one (svh_serial_s)")
    args = parser.parse_args()
    load = MachineLoad()
    if not args.hands.is_dir():
        print(f"hand corpus not found at {args.hands} (set ZEE_HANDS)", file=sys.stderr)
        return 2

    hands = {name: (args.hands / name / f"{name}.urdf", args.hands / name / f"{name}.srdf") for name in CORPUS_HANDS}
    hands |= {f"bundled:{name}": paths for name, paths in bundled().items()}
    rng = np.random.default_rng(args.seed)
    rows, missed = {}, []
    for name, (urdf, srdf) in hands.items():
        best, best_cpu, _, hand, result = timed(urdf, srdf, args.workers, args.repeat)
        ours = zee_pinches(result.catalog.actions)
        start = time.perf_counter()
        theirs, baseline_queries, check_s = baseline(hand, rng)
        baseline_s = time.perf_counter() - start - check_s
        for kind, found in theirs.items():
            for elements in sorted(found):
                covered = elements in ours[kind] or (kind == "pinch_loose" and elements in ours["pinch_tight"])
                if not covered:
                    missed.append(f"{name} {kind} {'-'.join(elements)}")
        rows[name] = {
            "zee_s": round(best, 4), "zee_cpu_s": round(best_cpu, 4), "zee_queries": result.queries,
            "baseline_s": round(baseline_s, 4),
            "baseline_queries": baseline_queries, "actions": len(result.catalog.actions),
            "zee_pinches": {k: len(v) for k, v in ours.items()},
            "baseline_pinches": {k: len(v) for k, v in theirs.items()},
        }
        print(f"{name:28s} zee {best:7.3f} s ({result.queries:6d} queries)  baseline {baseline_s:7.3f} s "
              f"({baseline_queries:7d})  zee {rows[name]['zee_pinches']}  baseline {rows[name]['baseline_pinches']}",
              file=sys.stderr)
    for line in missed:
        print(f"MISSED {line}", file=sys.stderr)
    wild = wild_rows(args.wild, args.workers, args.repeat) if args.wild.is_dir() else {}
    serial_svh_s = timed(*hands["schunk"], 1, args.repeat)[0] if args.workers > 1 else rows["schunk"]["zee_s"]
    corpus = [n for n in rows if not n.startswith("bundled:")]
    figures = {
        "svh_s": rows["schunk"]["zee_s"],
        "svh_serial_s": round(serial_svh_s, 4),
        "workers": args.workers,
        "corpus_s": round(sum(rows[n]["zee_s"] for n in corpus), 4),
        "baseline_svh_s": rows["schunk"]["baseline_s"],
        "baseline_corpus_s": round(sum(rows[n]["baseline_s"] for n in corpus), 4),
        "svh_speedup": round(rows["schunk"]["baseline_s"] / rows["schunk"]["zee_s"], 2),
        "corpus_speedup": round(sum(rows[n]["baseline_s"] for n in corpus) / sum(rows[n]["zee_s"] for n in corpus), 2),
        "missed_vs_baseline": len(missed),
        "missed": missed,
        "hands": rows,
        "wild_max_s": max((r["zee_s"] for r in wild.values()), default=None),
        "wild_over_target": sorted(n for n, r in wild.items() if r["zee_s"] > WILD_TARGET_S),
        "wild": wild,
        # The same figures in CPU seconds of this process and its workers: on a machine shared with other work
        # they move far less than wall time (the targets are wall time on a quiet machine).
        "svh_cpu_s": rows["schunk"]["zee_cpu_s"],
        "corpus_cpu_s": round(sum(rows[n]["zee_cpu_s"] for n in corpus), 4),
        "wild_max_cpu_s": max((r["zee_cpu_s"] for r in wild.values()), default=None),
        "contact_resolution_m": CONTACT_RESOLUTION,
        **load.report(),
    }
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
