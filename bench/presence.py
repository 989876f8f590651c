"""Liveliness at fleet scale with plain zenoh: a liveliness query against a liveliness subscriber.

    python bench/presence.py [--tokens 300]

Two child processes declare the tokens (half each); a third session asks for them both ways. zenoh 1.10's
liveliness query matching more than 256 tokens does not return within its timeout: it runs in a child
process that is killed after ``--give-up`` seconds. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import zenoh

from zee import bus

SPACE = bus.KeySpace(root="bench")  # apart from any zee running on the machine
KEY = SPACE.all_alive("hal")


def config(listen: list[str], connect: list[str]) -> zenoh.Config:
    return zenoh.Config.from_json5(json.dumps({"mode": "peer", "listen": {"endpoints": listen},
                                               "connect": {"endpoints": connect},
                                               "scouting": {"multicast": {"enabled": False}}}))


def child_tokens(port: int, lo: int, hi: int) -> None:
    with zenoh.open(config([bus.loopback(0)], [bus.loopback(port)])) as s:
        tokens = [s.liveliness().declare_token(SPACE.hand(f"h{i}").alive("hal")) for i in range(lo, hi)]
        print("READY", flush=True)
        sys.stdin.read()  # until the parent closes our stdin
        for t in tokens:
            t.undeclare()


def child_query(port: int, timeout: float) -> None:
    with zenoh.open(config([bus.loopback(0)], [bus.loopback(port)])) as s:
        time.sleep(1.0)
        start = time.monotonic()
        n = sum(1 for r in s.liveliness().get(KEY, timeout=timeout) if r.ok is not None)
        print(json.dumps({"tokens": n, "seconds": time.monotonic() - start}), flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--tokens", type=int, default=300)
    parser.add_argument("--timeout", type=float, default=2.0, help="the liveliness query's own timeout")
    parser.add_argument("--give-up", type=float, default=20.0, help="kill the query's process after this long")
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        if args.child[0] == "tokens":
            child_tokens(*map(int, args.child[1:]))
        else:
            child_query(int(args.child[1]), float(args.child[2]))
        return 0
    port = bus.free_port()
    result: dict[str, object] = {"tokens": args.tokens, "query_timeout_s": args.timeout}
    with zenoh.open(config([bus.loopback(port)], [])):
        half = args.tokens // 2
        kids = [subprocess.Popen([sys.executable, __file__, "--child", "tokens", str(port), str(lo), str(hi)],
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                for lo, hi in ((0, half), (half, args.tokens))]
        for k in kids:
            assert k.stdout is not None and k.stdout.readline().strip() == "READY"
        with zenoh.open(config([bus.loopback(0)], [bus.loopback(port)])) as s:
            time.sleep(1.0)
            seen: set[str] = set()
            start = time.monotonic()
            sub = s.liveliness().declare_subscriber(KEY, lambda smp: seen.add(str(smp.key_expr)), history=True)
            while len(seen) < args.tokens and time.monotonic() - start < args.give_up:
                time.sleep(0.005)
            result["subscriber"] = {"tokens": len(seen), "seconds": round(time.monotonic() - start, 3)}
            sub.undeclare()
        query = subprocess.Popen([sys.executable, __file__, "--child", "query", str(port), str(args.timeout)],
                                 stdout=subprocess.PIPE, text=True)
        try:
            out, _ = query.communicate(timeout=args.give_up)
            result["query"] = json.loads(out)
        except subprocess.TimeoutExpired:
            query.kill()
            query.wait()
            result["query"] = {"tokens": None, "seconds": None, "hung_past_s": args.give_up}
        for k in kids:
            assert k.stdin is not None
            k.stdin.close()
            k.wait(10)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
