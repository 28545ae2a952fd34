"""What a tap reader costs a run: `safepix bench pipeline` side by side with
no reader, a reader that stalls (subscribes, reads one transition, then
never again) and a reader that reads everything it gets, interleaved.

    python python/bench_tap.py [--reps 3] [--actors 2] [--seconds 5]

Prints one JSON object: frames per second through the learner per
condition (median of the reps) and each condition over no reader.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

READER = """
import sys, time, safepix_tap
run = safepix_tap.latest_run(timeout=60)
n = 0
for t in safepix_tap.transitions(run):
    n += 1
    if sys.argv[1] == "stall":
        time.sleep(3600)
print(n)
"""


def safepix_bin() -> str:
    if "SAFEPIX_BIN" in os.environ:
        return os.environ["SAFEPIX_BIN"]
    target = os.environ.get("CARGO_TARGET_DIR", str(HERE.parent / "target"))
    return str(Path(target) / "release" / "safepix")


def once(condition: str, actors: int, seconds: float) -> float:
    bench = subprocess.Popen(
        [safepix_bin(), "bench", "pipeline", "--actors", str(actors),
         "--seconds", str(seconds), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )
    reader = None
    if condition != "none":
        env = dict(os.environ, PYTHONPATH=str(HERE))
        reader = subprocess.Popen([sys.executable, "-c", READER, condition], env=env,
                                  stdout=subprocess.DEVNULL)
    out, _ = bench.communicate(timeout=600)
    if reader is not None:
        reader.kill()
        reader.wait()
    time.sleep(1)
    return json.loads(out.strip().splitlines()[-1])["frames_per_sec"]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--seconds", type=float, default=5.0)
    a = p.parse_args()
    conditions = ["none", "stalled", "reading"]
    rates = {c: [] for c in conditions}
    for _ in range(a.reps):
        for c in conditions:
            rates[c].append(once("stall" if c == "stalled" else c, a.actors, a.seconds))
    median = {c: statistics.median(v) for c, v in rates.items()}
    print(json.dumps({
        "actors": a.actors,
        "seconds": a.seconds,
        "reps": a.reps,
        "frames_per_sec": rates,
        "median_frames_per_sec": median,
        "over_no_reader": {c: median[c] / median["none"] for c in conditions},
    }))


if __name__ == "__main__":
    main()
