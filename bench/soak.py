"""A `zee up` stack left running under load: presence losses and state gaps, as its clients see them.

    python bench/soak.py --seconds 900

Starts ``python -m zee.cli up`` (its own credentials, catalogs and logs in a temporary home) and, once it is
ready, watches it from a client session of its seed, as ``zee grasp`` would join: every loss of a liveliness
token of the hand (HAL, commander, extractor) while its process lives is spurious, and so is every gap in the
HAL's 500 Hz state stream longer than the lease. At the end the commander's log is searched for the HAL
losses it noticed itself ("HAL lost"). The load average is sampled throughout. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh

from bench._load import MachineLoad
from zee import access, bus, credentials
from zee.lifecycle import stop

ROOT = Path(__file__).resolve().parents[1]
HAND = "five_finger"


class Watch:
    """Token losses and the longest silence of the state stream, from one client session."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.losses: list[tuple[float, str]] = []
        self.last_state: float | None = None
        self.gaps: list[float] = []  # silences longer than 0.1 s
        keys = bus.KeySpace().hand(HAND)
        self._subs = [session.liveliness().declare_subscriber(keys.alive_any, self._on_token),
                      session.declare_subscriber(keys.state, self._on_state)]

    def _on_token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            with self.lock:
                self.losses.append((time.monotonic(), str(sample.key_expr).rsplit("/", 1)[1]))

    def _on_state(self, _sample: zenoh.Sample) -> None:
        now = time.monotonic()
        with self.lock:
            if self.last_state is not None and now - self.last_state > 0.1:
                self.gaps.append(now - self.last_state)
            self.last_state = now

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=900.0)
    args = p.parse_args()
    load = MachineLoad()
    loads: list[float] = []
    port = bus.free_port()
    with tempfile.TemporaryDirectory(prefix="zee-bench-soak-") as tmp:
        home = Path(tmp)
        env = {**os.environ, "PYTHONPATH": str(ROOT), "ZEE_CONFIG_DIR": str(home / "config"),
               "XDG_DATA_HOME": str(home / "data"), "XDG_STATE_HOME": str(home / "state"),
               "ZEE_STATE_DIR": str(home / "journal"), "PYTHONUNBUFFERED": "1"}
        for name in ("ZEE_CONNECT", "ZEE_LISTEN", "ZEE_MODE", "ZEE_ZENOH_CONFIG", "ZEE_USER"):
            env.pop(name, None)
        up = subprocess.Popen([sys.executable, "-m", "zee.cli", "up", "--port", str(port), "--no-record"], cwd=ROOT,
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            assert up.stderr is not None
            for line in up.stderr:
                if "is ready" in line:
                    break
            else:
                raise RuntimeError(f"zee up never got ready (exit code {up.poll()})")
            threading.Thread(target=up.stderr.read, daemon=True).start()  # keep its pipe flowing
            creds = credentials.installation(env, access.OPERATOR)
            conf = credentials.secure(bus.client_config([bus.loopback(port)]), creds)
            with bus.open_session(conf) as session:
                watch = Watch(session)
                end = time.monotonic() + args.seconds
                while time.monotonic() < end and up.poll() is None:
                    time.sleep(min(5.0, max(end - time.monotonic(), 0.0)))
                    loads.append(os.getloadavg()[0])
                alive = up.poll() is None
                watch.close()
        finally:
            stop(up, signal.SIGINT, 20.0)  # as a user stops it: Ctrl-C, then a kill if it hangs
        log = home / "state" / "zee" / "logs" / "commander.log"
        lost = log.read_text(errors="replace").count("HAL lost") if log.exists() else None
    print(load.describe(), file=sys.stderr)
    print(json.dumps({
        "seconds": args.seconds, "stack_survived": alive,
        "load_min": round(min(loads), 1) if loads else None,
        "load_mean": round(sum(loads) / len(loads), 1) if loads else None,
        "spurious_token_losses": [name for _, name in watch.losses], "commander_hal_lost": lost,
        "state_gaps_over_0_1_s": len(watch.gaps), "state_gap_max_s": round(max(watch.gaps, default=0.0), 3),
        "state_gaps_over_lease": sum(g > bus.DEFAULT_LEASE_MS / 1000 for g in watch.gaps),
        "lease_ms": bus.DEFAULT_LEASE_MS, **load.report(),
    }))


if __name__ == "__main__":
    main()
