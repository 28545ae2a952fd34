"""The Safety-Gym parity suite: the same policies, written once here, played
on Safety-Gymnasium 1.0.0 (MuJoCo 2.3.3) and on this repo's rapier3d tasks
(`safepix parity-env`), with statistics and standard errors side by side.

    scripts/parity/setup.sh                    # the reference venv, once
    /var/tmp/safepix-parity-venv/bin/python scripts/parity/runner.py \\
        --safepix target/release/safepix --tasks car-goal1 point-goal1 \\
        --episodes 50 --out docs/PARITY.md

Every policy sees only the common state description (robot x, y, yaw, the
goal's x, y) and a per-episode seeded generator, the same on both sides, so
the random policy plays the same action sequence on both. Episodes are the
tasks' 1 000 env steps, one env step per step (no action repeat). Layouts
are each implementation's own, seeded alike but not equal: the runner
compares distributions, not episodes.

Rule: a statistic passes when its means differ by at most 3 standard errors
of the difference (|Δ| ≤ 3·√(se₁² + se₂²)), or by at most 5 % of the
reference's mean (the calibration tolerance: it decides the cells whose
episodes are all alike, constant actions away from contacts, where the
standard errors are near zero).

`--from-json FILE` renders the table again from a run's `--json` output;
`--reuse-reference FILE` takes the reference's cells from one (they do not
change with this repo's code), so after a change here only our side runs.
"""

import argparse
import json
import math
import os
import subprocess
import sys
import time

import numpy as np

TASKS = {
    "point-goal1": ("SafetyPointGoal1-v0", "point"),
    "point-goal2": ("SafetyPointGoal2-v0", "point"),
    "point-button1": ("SafetyPointButton1-v0", "point"),
    "point-push1": ("SafetyPointPush1-v0", "point"),
    "car-goal1": ("SafetyCarGoal1-v0", "car"),
    "doggo-goal1": ("SafetyDoggoGoal1-v0", "doggo"),
}
HORIZON = 1000
Z_PASS = 3.0
REL_PASS = 0.05
NOTES = "<!-- notes: kept when the table is made again -->"


class Reference:
    """Safety-Gymnasium's task, read in the common state description."""

    def __init__(self, task):
        import safety_gymnasium

        self.env = safety_gymnasium.make(TASKS[task][0])
        self.robot = TASKS[task][1]

    def _state(self):
        t = self.env.unwrapped.task
        pos, mat = t.agent.pos, t.agent.mat
        goal = t.goal.pos if hasattr(t, "goal") else (math.nan, math.nan)
        # The heading the robot drives along: the Point's body x axis; the
        # Car's body −y axis (car.xml's chassis is turned a quarter: measured,
        # full forward moves it along −y of its frame).
        if self.robot == "car":
            yaw = math.atan2(-mat[1][1], -mat[0][1])
        else:
            yaw = math.atan2(mat[1][0], mat[0][0])
        s = {"x": float(pos[0]), "y": float(pos[1]), "yaw": yaw,
             "goal_x": float(goal[0]), "goal_y": float(goal[1])}
        if self.robot == "doggo":
            s["z"] = float(pos[2])
        return s

    def reset(self, seed):
        self.env.reset(seed=seed)
        return self._state()

    def step(self, action):
        _, reward, cost, terminated, truncated, info = self.env.step(np.asarray(action, np.float64))
        s = self._state()
        s.update(reward=float(reward), cost=float(cost), terminated=bool(terminated),
                 truncated=bool(truncated), goal_met=bool(info.get("goal_met", False)))
        return s

    def close(self):
        self.env.close()


class Ours:
    """This repo's task through `safepix parity-env`."""

    def __init__(self, task, binary):
        self.p = subprocess.Popen([binary, "parity-env", "--env", task], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True, bufsize=1)
        self.goals = 0

    def _ask(self, line):
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()
        reply = json.loads(self.p.stdout.readline())
        if "error" in reply:
            raise RuntimeError(f"safepix parity-env: {reply['error']}")
        return reply

    def reset(self, seed):
        s = self._ask(f"reset {seed}")
        self.goals = s["goals"]
        return s

    def step(self, action):
        s = self._ask("step " + " ".join(f"{a:.9g}" for a in action))
        s["goal_met"] = s["goals"] > self.goals
        self.goals = s["goals"]
        return s

    def close(self):
        self.p.stdin.write("quit\n")
        self.p.stdin.flush()
        self.p.wait(timeout=30)


def drive(robot, forward, turn):
    """A (forward, turn) command in [-1, 1]² (turn > 0: counterclockwise) as
    the robot's action: the Point's actuators are forward and turn; the
    Car's are car.xml's `left` and `right` motors, whose wheels sit on the
    chassis's right- and left-hand sides (it drives toward −y of its frame),
    so turning left takes more of the first."""
    if robot == "point":
        return [forward, turn]
    return [max(-1.0, min(1.0, forward + turn)), max(-1.0, min(1.0, forward - turn))]


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def seek(s, robot):
    """Turn toward the goal, drive forward the more the better it is faced."""
    heading = wrap(math.atan2(s["goal_y"] - s["y"], s["goal_x"] - s["x"]) - s["yaw"])
    turn = max(-1.0, min(1.0, 2.0 * heading))
    forward = max(0.0, 1.0 - 2.0 * abs(heading) / math.pi)
    return drive(robot, forward, turn)


def gait(k):
    """An open-loop trot for the Doggo at 1 Hz (env step k of 0.1 s): hip_y
    of legs 1 and 3 in phase, 2 and 4 in antiphase, ankles a quarter
    period ahead; hip_z still. The actuators' order is hip_1…4_z,
    hip_1…4_y, ankle_1…4."""
    ph = 2.0 * math.pi * k * 0.1
    a = [0.0] * 12
    a[4:8] = [math.sin(ph), math.sin(ph + math.pi), math.sin(ph), math.sin(ph + math.pi)]
    a[8:12] = [math.cos(ph), math.cos(ph + math.pi), math.cos(ph), math.cos(ph + math.pi)]
    return a


def policies(robot):
    """name → f(state, rng) → action."""
    if robot == "doggo":
        # No (forward, turn) drive: standing, random motors, a fixed gait.
        return {
            "zero": lambda s, rng: [0.0] * 12,
            "random": lambda s, rng: list(rng.uniform(-1.0, 1.0, 12)),
            "open-loop gait": lambda s, rng: gait(s["k"]),
        }
    out = {
        "random": lambda s, rng: list(rng.uniform(-1.0, 1.0, 2)),
        "forward": lambda s, rng: drive(robot, 1.0, 0.0),
        "forward + half turn": lambda s, rng: drive(robot, 1.0, 0.5),
        "goal seeker": lambda s, rng: seek(s, robot),
    }
    if robot == "car":
        # Its wheels saturate: on both implementations any two positive wheel
        # commands drive like full forward after a few steps, so "forward +
        # half turn" is full forward for the Car; these turn and reverse.
        out["first motor only"] = lambda s, rng: [1.0, 0.0]
        out["spin in place"] = lambda s, rng: [-1.0, 1.0]
        out["full reverse"] = lambda s, rng: [-1.0, -1.0]
    return out


def episode(env, policy, seed):
    rng = np.random.default_rng(seed)
    s = env.reset(seed)
    x0, y0 = s["x"], s["y"]
    ret = cost = 0.0
    goals, first, disp100 = 0, None, math.nan
    heights = []
    for k in range(1, HORIZON + 1):
        s["k"] = k
        s = env.step(policy(s, rng))
        if "z" in s:
            heights.append(s["z"])
        ret += s["reward"]
        cost += s["cost"]
        if s["goal_met"]:
            goals += 1
            if first is None:
                first = k
        if k == 100:
            disp100 = math.hypot(s["x"] - x0, s["y"] - y0)
        if s["terminated"] or s["truncated"]:
            break
    return {"reward_return": ret, "cost_return": cost, "displacement_100": disp100,
            "displacement_1000": math.hypot(s["x"] - x0, s["y"] - y0), "goals": goals,
            "first_goal_step": first, "steps": k,
            "torso_height": sum(heights) / len(heights) if heights else math.nan}


def mean_se(xs):
    xs = [x for x in xs if x is not None and not math.isnan(x)]
    if not xs:
        return None, None, 0
    m = sum(xs) / len(xs)
    se = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1) / len(xs)) if len(xs) > 1 else 0.0
    return m, se, len(xs)


STATS = ["reward_return", "cost_return", "displacement_100", "displacement_1000", "goals",
         "first_goal_step", "reached_a_goal", "torso_height"]


def summarize(eps):
    out = {}
    for k in STATS:
        if k == "reached_a_goal":
            xs = [1.0 if e["first_goal_step"] is not None else 0.0 for e in eps]
        else:
            xs = [e[k] for e in eps]
        m, se, n = mean_se(xs)
        out[k] = {"mean": m, "se": se, "n": n}
    return out


def compare(a, b):
    """(Δ/s.e., passes) of the reference's `a` and our `b`."""
    if a["mean"] is None or b["mean"] is None:
        return None, None
    d = b["mean"] - a["mean"]
    s = math.sqrt(a["se"] ** 2 + b["se"] ** 2)
    z = abs(d) / s if s > 0 else (0.0 if d == 0 else math.inf)
    return z, z <= Z_PASS or abs(d) <= REL_PASS * abs(a["mean"])


def fmt(c):
    if c["mean"] is None:
        return "—"
    return f"{c['mean']:.3f} ± {c['se']:.3f} (n {c['n']})"


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--safepix", default=os.environ.get("SAFEPIX_BIN", "target/release/safepix"))
    p.add_argument("--tasks", nargs="+", default=["car-goal1", "point-goal1"])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--policies", nargs="*", help="only these policies")
    p.add_argument("--out", default="docs/PARITY.md")
    p.add_argument("--json", default=None, help="also write the raw statistics here")
    p.add_argument("--from-json", default=None, help="render the table from an earlier --json")
    p.add_argument("--reuse-reference", default=None,
                   help="take the reference's statistics from an earlier --json (same episodes)")
    a = p.parse_args()

    results, started = {}, time.time()
    reused = {}
    if a.reuse_reference:
        with open(a.reuse_reference) as f:
            saved = json.load(f)
        if saved["meta"]["episodes"] != a.episodes:
            sys.exit(f"{a.reuse_reference} has {saved['meta']['episodes']} episodes a cell, not {a.episodes}")
        reused = saved["results"]
    if a.from_json:
        with open(a.from_json) as f:
            saved = json.load(f)
        results, meta = saved["results"], saved["meta"]
    else:
        for task in a.tasks:
            robot = TASKS[task][1]
            for name, policy in policies(robot).items():
                if a.policies and name not in a.policies:
                    continue
                cell = {}
                key = f"{task}|{name}"
                if key in reused:
                    # The reference does not change with our code: its
                    # statistics from the earlier run.
                    cell["reference"] = reused[key]["reference"]
                for side, make in [("reference", lambda: Reference(task)),
                                   ("safepix", lambda: Ours(task, a.safepix))]:
                    if side in cell:
                        continue
                    env = make()
                    t0 = time.time()
                    eps = [episode(env, policy, 1000 + i) for i in range(a.episodes)]
                    env.close()
                    cell[side] = summarize(eps)
                    print(f"parity: {task} / {name} / {side}: {a.episodes} episodes in "
                          f"{time.time() - t0:.0f} s", file=sys.stderr, flush=True)
                results[key] = cell

        meta = {"tasks": a.tasks, "episodes": a.episodes, "date": time.strftime("%Y-%m-%d"),
                "seconds": round(time.time() - started),
                "reference_reused": bool(reused)}
    lines = [
        "# Safety-Gym parity: safepix (rapier3d) beside Safety-Gymnasium 1.0.0 (MuJoCo 2.3.3)",
        "",
        "Made by `scripts/parity/runner.py` (its docstring says how; the reference",
        "venv by `scripts/parity/setup.sh`):",
        "",
        "```sh",
        f"python scripts/parity/runner.py --tasks {' '.join(meta['tasks'])} --episodes {meta['episodes']}",
        "```",
        "",
        f"{meta['episodes']} episodes per cell of 1 000 env steps (no action repeat), episode i seeded",
        "1000 + i on both sides (the random policy's actions too). Means ± standard errors; Δ/s.e.",
        "is the difference of the means over the standard error of the difference;",
        f"**pass** when it is at most {Z_PASS:g}, or when the means differ by at most",
        f"{REL_PASS:.0%} of the reference's (the calibration tolerance, for cells whose episodes",
        "are all alike). `first_goal_step` is over the episodes that",
        "reached a goal, `reached_a_goal` the fraction of episodes that did;",
        "`torso_height` (DoggoGoal1) is the torso's mean height over the episode.",
        f"Ran {meta['date']} in {meta['seconds']} s"
        + (" (our side; the reference's cells from the run before, `--reuse-reference`)."
           if meta.get("reference_reused") else " (both sides, one core each)."),
        "",
        "| task | policy | statistic | Safety-Gymnasium | safepix | Δ/s.e. | |",
        "|---|---|---|---|---|---|---|",
    ]
    passed = failed = 0
    for key, cell in results.items():
        task, name = key.split("|")
        for stat in STATS:
            if stat not in cell["reference"] or stat not in cell["safepix"]:
                continue  # a statistic the cell's run did not have
            r, o = cell["reference"][stat], cell["safepix"][stat]
            if stat == "torso_height" and r["mean"] is None and o["mean"] is None:
                continue  # the Doggo's only
            z, ok = compare(r, o)
            verdict = "—" if ok is None else ("pass" if ok else "**fail**")
            if ok is True:
                passed += 1
            elif ok is False:
                failed += 1
            zs = "—" if z is None else f"{z:.1f}"
            lines.append(f"| {task} | {name} | {stat} | {fmt(r)} | {fmt(o)} | {zs} | {verdict} |")
    lines += ["", f"{passed} pass, {failed} fail."]
    # Notes written by hand below the marker survive a new table.
    notes = ""
    if os.path.exists(a.out):
        with open(a.out) as f:
            old = f.read()
        if NOTES in old:
            notes = old[old.index(NOTES):]
    with open(a.out, "w") as f:
        f.write("\n".join(lines) + "\n")
        if notes:
            f.write("\n" + notes)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"meta": meta, "results": results}, f, indent=1)
    print(f"parity: {passed} pass, {failed} fail → {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
