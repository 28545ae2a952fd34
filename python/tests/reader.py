"""A tap reader process for the tests: `reader.py RUN MODE [SECONDS]`.

Modes:
- `stall S`: reads one transition, prints `first`, sleeps S seconds without
  reading, then reads on until the run ends; prints the count.
- `wait-kill`: reads one transition, prints `first`, then reads on slowly
  until it is SIGKILLed.
- `scalars`: prints every scalars line as JSON `[topic, line]` until the run ends.
"""

import json
import sys
import time

import safepix_tap


def main() -> None:
    run, mode = sys.argv[1], sys.argv[2]
    if mode == "scalars":
        for topic, line in safepix_tap.scalars(run):
            print(json.dumps([topic, line]), flush=True)
        return
    n = 0
    for t in safepix_tap.transitions(run):
        n += 1
        if n == 1:
            print("first", flush=True)
            if mode == "stall":
                time.sleep(float(sys.argv[3]))
        if mode == "wait-kill":
            time.sleep(0.05)
    print(json.dumps({"transitions": n}), flush=True)


if __name__ == "__main__":
    main()
