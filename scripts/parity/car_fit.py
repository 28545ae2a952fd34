"""How the Car's time constants (envs/src/safety_gym/robot.rs, `car`) were
fitted to Safety-Gymnasium 1.0.0: its step responses and its random walk.

    python scripts/parity/car_fit.py measure   # the reference's responses and per-step regressions
    python scripts/parity/car_fit.py model     # the model's responses and random walk at robot.rs's constants
    python scripts/parity/car_fit.py search    # a local search from those constants

Speeds are the chassis's finite-difference speed along its heading per env
step of 0.04 s, as the parity runner measures displacement. The model is
robot.rs's, step for step: the velocity set at a step's start carries the
chassis through it (rapier's one step of 40 ms). The random walk uses the
runner's action stream (numpy's default_rng(1000 + episode)).
"""

import math
import sys

import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])
DT = 0.04
F, R, S, Z = [1, 1], [-1, -1], [-1, 1], [0, 0]
TESTS = {  # name: (actions, first step shown)
    "fwd": ([F] * 12, 0), "rev": ([R] * 12, 0), "spin": ([S] * 12, 0),
    "fwd->zero": ([F] * 30 + [Z] * 8, 30), "fwd->spin": ([F] * 30 + [S] * 8, 30),
    "fwd->rev": ([F] * 30 + [R] * 10, 30),
}
# Measured with `measure` (2026-12-15): speeds (spin: yaw rates) per env step.
REF = {
    "fwd": [0.133, 0.287, 0.431, 0.526, 0.588, 0.636, 0.675, 0.713, 0.736, 0.756, 0.771, 0.773],
    "rev": [-0.062, -0.143, -0.200, -0.243, -0.284, -0.322, -0.359, -0.399, -0.438, -0.466, -0.492, -0.523],
    "spin": [-0.70, -1.30, -1.38, -1.58, -1.36, -1.52, -1.34, -1.32, -1.36, -1.38, -1.32, -1.31],
    "fwd->zero": [0.654, 0.436, 0.207, 0.075, 0.010, -0.002, -0.001, 0.0],
    "fwd->spin": [0.644, 0.488, 0.315, 0.176, 0.087, 0.043, 0.007, -0.015],
    "fwd->rev": [0.635, 0.466, 0.260, 0.043, -0.105, -0.150, -0.222, -0.250, -0.279, -0.326],
}
WALK = dict(d100=0.338, d1000=3.031, u_mean=0.083)  # 50 episodes (docs/PARITY.md)
P = dict(tf=0.141, trb=0.262, trr=0.41, ts=0.114, tw=0.053, twd=0.087, top=0.785, spin=1.32)


def model(p):
    """robot.rs's Car: (u, w) → (u, w) for one env step of `a`."""
    def step(u, w, a):
        r, l = (max(-1.0, min(1.0, c / 0.02)) for c in a)
        ws = p["spin"] * (r - l) / 2
        us = p["top"] * (l + r) / 2 * (1 - abs(ws) / p["spin"])
        if us < 0:
            us *= 0.985
        drive = abs(l + r) / 2
        tau = p["trb"] if us < 0 and u > 0 else p["trr"] if us < 0 else p["tf"]
        tau = drive * tau + (1 - drive) * p["ts"]
        tw = p["tw"] if abs(ws) > 0.5 * p["spin"] else p["twd"]
        return u + (us - u) * (1 - math.exp(-DT / tau)), w + (ws - w) * (1 - math.exp(-DT / tw))
    return step


def responses(step):
    out = {}
    for name, (acts, o) in TESTS.items():
        u = w = 0.0
        us, ws = [], []
        for a in acts:
            u, w = step(u, w, [a[0] * 0.02, a[1] * 0.02])
            us.append(u)
            ws.append(w)
        out[name] = (ws if name == "spin" else us)[o:o + len(REF[name])]
    return out


def walk(step, episodes=50):
    d100, d1000, um = [], [], []
    for ep in range(episodes):
        rng = np.random.default_rng(1000 + ep)
        u = w = x = y = yaw = 0.0
        for k in range(1, 1001):
            u, w = step(u, w, list(rng.uniform(-1, 1, 2)))
            yaw += w * DT
            x += u * math.cos(yaw) * DT
            y += u * math.sin(yaw) * DT
            um.append(u)
            if k == 100:
                d100.append(math.hypot(x, y))
        d1000.append(math.hypot(x, y))
    return dict(d100=float(np.mean(d100)), d1000=float(np.mean(d1000)), u_mean=float(np.mean(um)))


def score(p, episodes=30):
    r = responses(model(p))
    e1 = np.mean([np.sqrt(np.mean((np.array(r[k]) - REF[k]) ** 2)) / np.mean(np.abs(REF[k])) for k in REF])
    w = walk(model(p), episodes)
    e2 = sum(abs(w[k] - WALK[k]) / WALK[k] * (0.5 if k == "u_mean" else 1.0) for k in WALK)
    return e1 + e2, w


def measure():
    import runner
    env = runner.Reference("car-goal1")
    for name, (acts, o) in TESTS.items():
        s = env.reset(7)
        us, ws = [], []
        for a in acts:
            s2 = env.step(a)
            yaw = s2["yaw"] - 0.5 * runner.wrap(s2["yaw"] - s["yaw"])
            us.append(((s2["x"] - s["x"]) * math.cos(yaw) + (s2["y"] - s["y"]) * math.sin(yaw)) / DT)
            ws.append(runner.wrap(s2["yaw"] - s["yaw"]) / DT)
            s = s2
        print(name, " ".join(f"{v:.3f}" for v in (ws if name == "spin" else us)[o:o + 12]))
    # Under random actions: u' against u per command class (the regime an
    # exploring agent is in, which the step responses do not show).
    rows = []
    for ep in range(10):
        rng = np.random.default_rng(1000 + ep)
        s, up = env.reset(1000 + ep), 0.0
        for _ in range(1000):
            a = list(rng.uniform(-1, 1, 2))
            s2 = env.step(a)
            yaw = s2["yaw"] - 0.5 * runner.wrap(s2["yaw"] - s["yaw"])
            u = ((s2["x"] - s["x"]) * math.cos(yaw) + (s2["y"] - s["y"]) * math.sin(yaw)) / DT
            rows.append((up, np.sign(a[0]), np.sign(a[1]), u))
            s, up = s2, u
    env.close()
    rows = np.array(rows)
    for name, m in [("forward", (rows[:, 1] > 0) & (rows[:, 2] > 0)),
                    ("reverse", (rows[:, 1] < 0) & (rows[:, 2] < 0)),
                    ("spin", rows[:, 1] != rows[:, 2])]:
        a, b = np.linalg.lstsq(np.vstack([np.ones(m.sum()), rows[m, 0]]).T, rows[m, 3], rcond=None)[0]
        print(f"random actions, {name}: u' = {a:+.3f} + {b:.3f} u (τ = {-DT / math.log(b):.3f} s)")


def main():
    what = sys.argv[1] if len(sys.argv) > 1 else "model"
    if what == "measure":
        return measure()
    if what == "model":
        r = responses(model(P))
        for k in REF:
            print(k, " ".join(f"{v:.3f}" for v in r[k]), "| reference", " ".join(f"{v:.3f}" for v in REF[k]))
        print("random walk", {k: round(v, 3) for k, v in walk(model(P)).items()}, "reference", WALK)
        return
    rng = np.random.default_rng(1)
    best, bw = score(P)
    p = dict(P)
    for i in range(70):
        q = {k: (float(np.clip(v * math.exp(rng.normal(0, 0.15)), 0.015, 0.8))
                 if k in ("tf", "trb", "trr", "ts", "tw", "twd") else v) for k, v in p.items()}
        s, w = score(q)
        if s < best:
            best, bw, p = s, w, q
            print(i, f"{s:.3f}", {k: round(v, 3) for k, v in q.items()}, {k: round(v, 3) for k, v in w.items()})


if __name__ == "__main__":
    main()
