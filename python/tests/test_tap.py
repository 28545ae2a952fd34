"""The tap against real runs of this checkout's `safepix` binary.

Run by scripts/test.sh (hence by .ci/run) after the Rust tests:
    SAFEPIX_BIN=target/release/safepix python -m unittest discover -s python/tests -v
"""

import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
import unittest
from pathlib import Path

import ctypes
import numpy as np

import safepix_tap
from safepix_tap import ScalarsLine, Transition, TransitionHeader

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
WATCHDOG = 240.0


def safepix_bin() -> str:
    if "SAFEPIX_BIN" in os.environ:
        return os.environ["SAFEPIX_BIN"]
    target = os.environ.get("CARGO_TARGET_DIR", str(REPO / "target"))
    return str(Path(target) / "release" / "safepix")


class Run:
    """A `safepix` command in the background, its stderr read for the run id."""

    def __init__(self, args):
        self.err = tempfile.TemporaryFile(mode="w+")  # closed in wait()
        self.proc = subprocess.Popen(
            [safepix_bin(), *args],
            stdout=subprocess.PIPE,
            stderr=self.err,
            text=True,
        )

    def stderr(self) -> str:
        self.err.seek(0)
        return self.err.read()

    def run_id(self, nth: int = 0) -> str:
        """The id of the `nth` run this command started (waits, bounded)."""
        deadline = time.monotonic() + WATCHDOG
        while time.monotonic() < deadline:
            ids = re.findall(r"^safepix: run ([0-9a-f]{16}):", self.stderr(), re.M)
            if len(ids) > nth:
                return ids[nth]
            if self.proc.poll() is not None:
                raise AssertionError(f"exited before run {nth}: {self.stderr()[-3000:]}")
            time.sleep(0.05)
        raise AssertionError("no run id in time")

    def wait(self) -> dict:
        out, _ = self.proc.communicate(timeout=WATCHDOG)
        err = self.stderr()
        self.err.close()
        assert self.proc.returncode == 0, f"safepix failed: {err[-3000:]}"
        return json.loads(out.strip().splitlines()[-1])


def reader(run_id: str, *mode) -> subprocess.Popen:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "python"), env.get("PYTHONPATH", "")])
    return subprocess.Popen(
        [sys.executable, str(HERE / "reader.py"), run_id, *mode],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )


def read_line(p: subprocess.Popen) -> str:
    """The reader's next stdout line (bounded by the test's watchdog)."""
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(p.stdout, selectors.EVENT_READ)
    if not sel.select(timeout=WATCHDOG):
        raise AssertionError("the reader printed nothing in time")
    return p.stdout.readline().strip()


def assert_no_leftovers(test: unittest.TestCase, run_id: str) -> None:
    deadline = time.monotonic() + 10
    while True:
        shm = [f for f in os.listdir("/dev/shm") if f.startswith(f"spx{run_id}_")]
        root = Path(safepix_tap.ROOT) / run_id
        if not shm and not root.exists():
            return
        if time.monotonic() > deadline:
            test.fail(f"run {run_id} left {shm} / {root.exists()}")
        time.sleep(0.1)


class Layout(unittest.TestCase):
    """The ctypes mirrors against the Rust layouts (`safepix layout`)."""

    def test_the_mirrors_match_the_rust_layouts(self):
        out = subprocess.run(
            [safepix_bin(), "layout", "--run-id", "1a2b"], check=True, capture_output=True, text=True
        ).stdout
        layout = json.loads(out)
        self.assertEqual(layout["schema_version"], safepix_tap.SCHEMA_VERSION)
        for name, mirror in [
            ("TransitionHeader", TransitionHeader),
            ("Transition", Transition),
            ("ScalarsLine", ScalarsLine),
        ]:
            rust = layout["types"][name]
            self.assertEqual(mirror.type_name(), rust["type_name"], name)
            self.assertEqual(ctypes.sizeof(mirror), rust["size"], name)
            self.assertEqual(ctypes.alignment(mirror), rust["align"], name)
            ours = {f[0]: getattr(mirror, f[0]).offset for f in mirror._fields_}
            self.assertEqual(ours, rust["fields"], f"{name}: field offsets")
        for key, value in layout["flags"].items():
            self.assertEqual(getattr(safepix_tap, key), value, key)
        for key in ["FRAME_SIDE", "FRAME_BYTES", "MAX_ACTION_DIM", "MAX_STATE_DIM",
                    "SCALARS_TOPIC_BYTES", "SCALARS_TEXT_BYTES"]:
            self.assertEqual(getattr(safepix_tap, key), layout["constants"][key], key)
        run = layout["run"]
        cfg = safepix_tap.config("1a2b")
        self.assertIn(run["iceoryx2_prefix"], str(cfg.global_cfg.prefix))
        self.assertIn(run["iceoryx2_root"], str(cfg.global_cfg.root_path))
        self.assertEqual(run["tap_transitions"], "safepix/0000000000001a2b/tap/transitions")


class Frames(unittest.TestCase):
    """Tapped transitions of a real collection run are those in its MCAP file."""

    def test_tapped_frames_match_the_runs_mcap_file(self):
        from mcap.reader import make_reader
        from mcap_protobuf.decoder import DecoderFactory

        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "nav.mcap"
            run = Run(["collect", "--env", "navigation", "--policy", "teacher",
                       "--episodes", "12", "--actors", "2", "--max-steps-per-sec", "300",
                       "--out", str(out)])
            run_id = run.run_id()
            tapped = {}
            for t in safepix_tap.transitions(run_id):
                self.assertEqual(t.frame.shape, (64, 64, 3))
                self.assertEqual(t.frame.dtype, np.uint8)
                tapped[(t.actor_id, t.incarnation, t.env_index, t.episode, t.step)] = t
            summary = run.wait()
            self.assertTrue(summary["frames"]["balanced"], summary["frames"])
            self.assertGreater(len(tapped), 200)

            # The file's episodes, keyed as the actors numbered them.
            with open(out, "rb") as f:
                reader = make_reader(f, decoder_factories=[DecoderFactory()])
                frames = [
                    np.frombuffer(image.data, np.uint8).reshape(image.height, image.width, 3)
                    for _, _, _, image in reader.iter_decoded_messages(topics=["/camera/rgb"])
                ]
            with open(out, "rb") as f:
                steps, episodes = [], {}
                for _, channel, message in make_reader(f).iter_messages(
                    topics=["/episode/step", "/episode/summary"]
                ):
                    record = json.loads(message.data)
                    if channel.topic == "/episode/step":
                        steps.append(record)
                    else:
                        episodes[record["episode"]] = record
            self.assertEqual(len(frames), len(steps))
            compared = 0
            for frame, step in zip(frames, steps):
                e = episodes[step["episode"]]
                key = (e["actor_id"], e["incarnation"], e["env_index"], e["actor_episode"], step["step"])
                t = tapped.get(key)
                if t is None:
                    continue  # before the reader subscribed
                self.assertTrue(np.array_equal(t.frame, frame), f"frame {key}")
                self.assertAlmostEqual(t.reward, step["reward"], places=5)
                self.assertAlmostEqual(t.cost, step["cost"], places=5)
                self.assertEqual(t.flags, step["flags"])
                self.assertEqual(t.relaxations, step["relaxations"])
                np.testing.assert_allclose(t.action, np.array(step["action"], np.float32), rtol=1e-6)
                np.testing.assert_allclose(t.state, np.array(step["state"]), rtol=1e-12)
                compared += 1
            self.assertGreater(compared, 200, "tapped steps found in the file")
            self.assertEqual(summary["learner"]["tap"]["failed"], 0, summary["learner"]["tap"])
            assert_no_leftovers(self, run_id)


def deterministic(run_dir: Path) -> Run:
    return Run(["train", "--algo", "safe-slac", "--env", "point-goal1", "--preset", "smoke",
                "--deterministic", "--set", "slac.env_steps=10000", "--run-dir", str(run_dir)])


def metrics(run_dir: Path, kind: str) -> list:
    lines = [json.loads(l) for l in (run_dir / "metrics.jsonl").read_text().splitlines() if l]
    return [l for l in lines if l.get("kind") == kind]


class Readers(unittest.TestCase):
    """Readers that stall for 10 s or are SIGKILLed change nothing in a run."""

    def test_a_stalled_and_a_killed_reader_change_nothing(self):
        with tempfile.TemporaryDirectory() as tmp:
            tapped_dir = Path(tmp) / "tapped"
            run = deterministic(tapped_dir)
            run_id = run.run_id()
            stalled = reader(run_id, "stall", "10")
            killed = reader(run_id, "wait-kill")
            scalars = reader(run_id, "scalars")
            self.assertEqual(read_line(stalled), "first")
            self.assertEqual(read_line(killed), "first")
            killed.send_signal(signal.SIGKILL)
            killed.wait(timeout=WATCHDOG)
            with_readers = run.wait()
            stalled_out = stalled.communicate(timeout=WATCHDOG)[0]
            scalar_lines = [json.loads(l) for l in scalars.communicate(timeout=WATCHDOG)[0].splitlines()]
            self.assertEqual(stalled.returncode, 0)
            self.assertGreater(json.loads(stalled_out.splitlines()[-1])["transitions"], 1)

            plain_dir = Path(tmp) / "plain"
            plain = deterministic(plain_dir).wait()

            for s in (with_readers, plain):
                self.assertTrue(s["frames"]["balanced"], s["frames"])
                self.assertEqual(s["frames"]["send_failures"], 0, s["frames"])
            for key in ["updates", "env_steps", "episodes", "lambda",
                        "eval_reward_return", "eval_cost_return"]:
                self.assertEqual(with_readers[key], plain[key], key)
            for kind in ["episode", "eval"]:
                self.assertEqual(metrics(tapped_dir, kind), metrics(plain_dir, kind), kind)
            # The scalars reader saw the run's lines as metrics.jsonl has them.
            episodes = [line for topic, line in scalar_lines if topic == "/slac/episode"]
            self.assertGreater(len(episodes), 0)
            logged = metrics(tapped_dir, "episode")
            for line in episodes:
                self.assertIn(line, logged)
            assert_no_leftovers(self, run_id)


if __name__ == "__main__":
    unittest.main()
