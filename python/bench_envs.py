"""Steps per second of the safepix tasks from Python, beside `safepix bench env`.

    python python/bench_envs.py [--seconds S] [--tasks point-goal1,car-goal1,reacher] [--bin target/release/safepix]

One JSON line per measurement: the single Gymnasium env (one step and its
64x64 frame per call, random actions drawn beforehand), the vector env at
N = 1, 2, 8, 32 (steps per second summed over its envs), and the binary's
`bench env` rate for the same task (one env step and render on one core), all
in this one run, so their ratios are measured side by side. Where
`safety_gymnasium` is importable, its vision task through the same loop too.
"""

import argparse
import json
import os
import subprocess
import time

import numpy as np

import safepix_envs

VISION_IDS = {"point-goal1": "SafetyPointGoal1Vision-v0", "car-goal1": "SafetyCarGoal1Vision-v0"}


def timed(step, seconds):
    """Calls `step()` for about `seconds`; returns (calls, elapsed)."""
    n, start = 0, time.perf_counter()
    while True:
        for _ in range(64):
            step()
        n += 64
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return n, elapsed


def single(task, seconds):
    env = safepix_envs.SafepixEnv(task)
    env.reset(seed=0)
    acts = np.random.default_rng(0).uniform(env.action_space.low, env.action_space.high, (4096,) + env.action_space.shape).astype(np.float32)
    i = [0]

    def step():
        _, _, terminated, truncated, _ = env.step(acts[i[0] % 4096])
        i[0] += 1
        if terminated or truncated:
            env.reset()

    n, s = timed(step, seconds)
    env.close()
    return n / s


def vector(task, num_envs, seconds):
    env = safepix_envs.make_vec(task, num_envs=num_envs)
    env.reset(seed=0)
    acts = np.random.default_rng(0).uniform(env.single_action_space.low, env.single_action_space.high,
                                            (256, num_envs) + env.single_action_space.shape).astype(np.float32)
    i = [0]

    def step():
        env.step(acts[i[0] % 256])
        i[0] += 1

    n, s = timed(step, seconds)
    threads = env._core.threads
    env.close()
    return n * num_envs / s, threads


def rust(binary, task):
    out = subprocess.run([binary, "bench", "env", "--env", task, "--json"], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])["frames_per_sec"]


def safety_gymnasium_rate(task, seconds):
    try:
        import safety_gymnasium
    except ImportError:
        return None
    env = safety_gymnasium.make(VISION_IDS[task])
    env.reset(seed=0)

    def step():
        out = env.step(env.action_space.sample())
        if out[3] or out[4]:
            env.reset()

    n, s = timed(step, seconds)
    return n / s


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--tasks", default="point-goal1,car-goal1,reacher")
    p.add_argument("--bin", default=os.environ.get("SAFEPIX_BIN", "target/release/safepix"))
    args = p.parse_args()
    for task in args.tasks.split(","):
        bench_env = rust(args.bin, task)
        one = single(task, args.seconds)
        print(json.dumps({"task": task, "interface": "single", "steps_per_sec": round(one), "bench_env_frames_per_sec": bench_env,
                          "ratio_to_bench_env": round(one / bench_env, 3)}), flush=True)
        for n in (1, 2, 8, 32):
            rate, threads = vector(task, n, args.seconds)
            print(json.dumps({"task": task, "interface": "vector", "num_envs": n, "threads": threads, "steps_per_sec": round(rate),
                              "ratio_to_single": round(rate / one, 3)}), flush=True)
        if task in VISION_IDS:
            sg = safety_gymnasium_rate(task, args.seconds)
            print(json.dumps({"task": task, "interface": "safety_gymnasium", "steps_per_sec": None if sg is None else round(sg),
                              "note": None if sg is not None else "safety_gymnasium is not installed here"}), flush=True)


if __name__ == "__main__":
    main()
