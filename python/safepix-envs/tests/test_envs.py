"""safepix_envs against Gymnasium's own checkers, its SyncVectorEnv, a
`safepix collect` MCAP file and bad input.

Run by scripts/test.sh (the README's test command) with SAFEPIX_BIN set to
the binary it built; the MCAP comparison skips, saying so, without it.
"""

import json
import os
import subprocess
import tempfile
import unittest
import warnings
from pathlib import Path

import gymnasium
import numpy as np
from gymnasium.utils.env_checker import check_env

import safepix_envs
from safepix_envs import SafepixEnv, _core

TASKS = list(safepix_envs.TASKS)


def actions(space, n, seed):
    """`n` reproducible actions inside `space`."""
    rng = np.random.default_rng(seed)
    return rng.uniform(space.low, space.high, size=(n,) + space.shape).astype(np.float32)


class Registration(unittest.TestCase):
    def test_every_task_is_registered_and_made_by_its_ids(self):
        self.assertEqual(sorted(TASKS), sorted(_core.tasks()))
        for name, part in safepix_envs.TASKS.items():
            env = gymnasium.make(f"safepix/{part}-v0")
            self.assertEqual(env.unwrapped.task, name)
            env.close()
        env = safepix_envs.make("SafetyPointGoal1Vision-v0")
        obs, _ = env.reset(seed=0)
        out = env.step(env.action_space.sample())
        self.assertEqual(len(out), 6, "Safety-Gymnasium's (obs, reward, cost, terminated, truncated, info)")
        self.assertEqual(out[2], out[5]["cost"])
        env.close()

    def test_an_unknown_id_raises_and_names_the_known_ones(self):
        with self.assertRaises(gymnasium.error.Error) as e:
            safepix_envs.make("SafetyPointGoal9Vision-v0")
        self.assertIn("SafetyPointGoal1Vision-v0", str(e.exception))
        with self.assertRaises(KeyError):
            _core.Env("no-such-task")


class Checker(unittest.TestCase):
    def test_gymnasiums_env_checker_passes_on_every_task(self):
        for name, part in safepix_envs.TASKS.items():
            with self.subTest(task=name):
                env = gymnasium.make(f"safepix/{part}-v0", render_mode="rgb_array")
                with warnings.catch_warnings():
                    warnings.simplefilter("error")  # a checker warning fails the test,
                    # but its advice to normalise a box: Navigation's actions are
                    # ±3 (the task's, as its authors define it).
                    warnings.filterwarnings("ignore", message=".*symmetric and normalized space")
                    check_env(env.unwrapped, skip_render_check=False)
                env.close()

    def test_spaces_and_episode_ends_are_the_tasks(self):
        for name, shape, horizon in [("point-goal1", (64, 64, 3), 1000), ("reacher", (3, 64, 64, 3), 100), ("navigation", (64, 64, 3), 100)]:
            env = SafepixEnv(name)
            self.assertEqual(env.observation_space.shape, shape)
            self.assertEqual(env.spec_horizon, horizon)
            env.reset(seed=1)
            steps, ended = 0, False
            while not ended:
                _, _, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape, np.float32))
                steps += 1
                ended = terminated or truncated
                self.assertFalse(terminated, f"{name}: the time limit truncates, the goal does not end it")
            self.assertEqual(steps, horizon, name)
            env.close()


class Determinism(unittest.TestCase):
    def test_the_same_seed_and_actions_give_identical_arrays(self):
        for name in TASKS:
            with self.subTest(task=name):
                runs = []
                for _ in range(2):
                    env = SafepixEnv(name)
                    obs, _ = env.reset(seed=11)
                    frames, rewards = [obs.copy()], []
                    for a in actions(env.action_space, 30, 5):
                        obs, r, _, _, info = env.step(a)
                        frames.append(obs.copy())
                        rewards.append((r, info["cost"]))
                    runs.append((np.stack(frames), rewards))
                    env.close()
                self.assertTrue(np.array_equal(runs[0][0], runs[1][0]))
                self.assertEqual(runs[0][1], runs[1][1])
                if name.startswith("point") or name.startswith("car"):
                    other = SafepixEnv(name)
                    self.assertFalse(np.array_equal(other.reset(seed=12)[0], runs[0][0][0]), "another seed, another layout")
                    other.close()


class Vector(unittest.TestCase):
    def compare(self, name, n, steps):
        ours = safepix_envs.make_vec(f"safepix/{safepix_envs.TASKS[name]}-v0", num_envs=n)
        sync = gymnasium.vector.SyncVectorEnv([lambda: SafepixEnv(name) for _ in range(n)])
        o1, _ = ours.reset(seed=21)
        o2, _ = sync.reset(seed=21)
        self.assertTrue(np.array_equal(o1, o2), f"{name}: reset")
        ended = 0
        for t, a in enumerate(actions(ours.action_space, steps, 9)):
            o1, r1, te1, tr1, i1 = ours.step(a)
            o2, r2, te2, tr2, i2 = sync.step(a)
            self.assertTrue(np.array_equal(o1, o2), f"{name}: obs at step {t}")
            np.testing.assert_array_equal(r1, r2.astype(np.float32), f"{name}: reward at step {t}")
            np.testing.assert_array_equal(te1, te2)
            np.testing.assert_array_equal(tr1, tr2)
            cost2 = i2.get("cost", np.zeros(n))
            np.testing.assert_array_equal(i1["cost"], np.asarray(cost2, np.float32), f"{name}: cost at step {t}")
            ended += int(np.sum(te1 | tr1))
        ours.close()
        sync.close()
        return ended

    def test_the_vector_env_matches_single_envs_stepped_in_sequence_bit_for_bit(self):
        # Past one horizon, so every env ends an episode and autoresets.
        for name in TASKS:
            with self.subTest(task=name):
                horizon = SafepixEnv(name).spec_horizon
                n = 2 if name == "doggo-goal1" else 3
                self.assertGreaterEqual(self.compare(name, n, horizon + 3), n, "every env ended an episode")

    def test_the_arrays_are_views_of_the_envs_buffers(self):
        env = safepix_envs.make_vec("point-goal1", num_envs=2)
        obs, _ = env.reset(seed=0)
        first = obs.copy()
        for _ in range(5):
            obs2, *_ = env.step(np.ones((2, 2), np.float32))
        self.assertIs(obs, obs2, "one buffer, overwritten")
        self.assertFalse(np.array_equal(first, obs2))
        env.close()


class Async(unittest.TestCase):
    def test_send_and_recv_step_each_env_as_step_does(self):
        # Env i's episode is the same whichever order the envs finish in:
        # compare each env's sequence through send/recv with a synchronous
        # vector env's.
        n, steps = 4, 40
        sync = safepix_envs.make_vec("car-goal1", num_envs=n)
        ours = safepix_envs.make_vec("car-goal1", num_envs=n, batch_size=1)
        o_sync, _ = sync.reset(seed=3)
        o_ours, _ = ours.reset(seed=3)
        self.assertTrue(np.array_equal(o_sync, o_ours))
        acts = actions(sync.single_action_space, steps * n, 4).reshape(steps, n, -1)
        expected = {i: [] for i in range(n)}
        for t in range(steps):
            obs, reward, *_ = sync.step(acts[t])
            for i in range(n):
                expected[i].append((obs[i].copy(), float(reward[i])))
        got = {i: [] for i in range(n)}
        ours.send(acts[0], env_id=list(range(n)))
        for _ in range(steps * n):
            obs, reward, _, _, info = ours.recv()
            i = int(info["env_id"][0])
            got[i].append((obs[0].copy(), float(reward[0])))
            if len(got[i]) < steps:
                ours.send(acts[len(got[i])][i][None], env_id=[i])
        for i in range(n):
            self.assertEqual(len(got[i]), steps, f"env {i}")
            for t, ((o1, r1), (o2, r2)) in enumerate(zip(expected[i], got[i])):
                self.assertTrue(np.array_equal(o1, o2), f"env {i} step {t}")
                self.assertEqual(r1, r2)
        sync.close()
        ours.close()

    def test_send_refuses_what_it_cannot_do(self):
        env = safepix_envs.make_vec("point-goal1", num_envs=3, batch_size=2)
        env.reset(seed=0)
        with self.assertRaisesRegex(RuntimeError, "in flight"):
            env.recv()
        env.send(np.zeros((1, 2), np.float32), env_id=[0])
        with self.assertRaisesRegex(ValueError, "not received"):
            env.send(np.zeros((1, 2), np.float32), env_id=[0])
        with self.assertRaisesRegex(ValueError, "not below"):
            env.send(np.zeros((1, 2), np.float32), env_id=[7])
        with self.assertRaisesRegex(RuntimeError, "recv"):
            env.step(np.zeros((3, 2), np.float32))
        bad = np.zeros((1, 2), np.float32)
        bad[0, 1] = np.nan
        with self.assertRaisesRegex(ValueError, "finite"):
            env.send(bad, env_id=[1])
        env.send(np.zeros((1, 2), np.float32), env_id=[2])
        obs, _, _, _, info = env.recv()
        self.assertEqual(sorted(info["env_id"].tolist()), [0, 2])
        env.close()


class BadInput(unittest.TestCase):
    def test_wrong_shapes_nan_actions_closed_envs_and_steps_before_reset_raise(self):
        env = SafepixEnv("point-goal1")
        with self.assertRaisesRegex(ValueError, "before reset"):
            env.step(np.zeros(2, np.float32))
        env.reset(seed=0)
        before = env.state()
        with self.assertRaisesRegex(ValueError, "shape"):
            env.step(np.zeros(3, np.float32))
        with self.assertRaisesRegex(ValueError, "finite"):
            env.step(np.array([np.nan, 0.0], np.float32))
        with self.assertRaisesRegex(ValueError, "finite"):
            env.step(np.array([0.0, np.inf], np.float32))
        np.testing.assert_array_equal(env.state(), before, "a refused action changes nothing")
        env.step(np.zeros(2, np.float32))
        env.close()
        with self.assertRaisesRegex(RuntimeError, "closed"):
            env.step(np.zeros(2, np.float32))
        with self.assertRaisesRegex(RuntimeError, "closed"):
            env.reset(seed=0)

        vec = safepix_envs.make_vec("point-goal1", num_envs=3)
        vec.reset(seed=0)
        with self.assertRaisesRegex(ValueError, "shape"):
            vec.step(np.zeros((2, 2), np.float32))
        bad = np.zeros((3, 2), np.float32)
        bad[1, 0] = np.nan
        with self.assertRaisesRegex(ValueError, "env 1: .*finite"):
            vec.step(bad)
        vec.close()
        with self.assertRaisesRegex(RuntimeError, "closed"):
            vec.step(np.zeros((3, 2), np.float32))
        with self.assertRaises(ValueError):
            _core.VecEnv("point-goal1", 0, 0)

    def test_an_episode_that_ended_must_be_reset(self):
        env = SafepixEnv("navigation")
        env.reset(seed=0)
        for _ in range(env.spec_horizon):
            env.step(np.zeros(2, np.float32))
        with self.assertRaisesRegex(ValueError, "ended"):
            env.step(np.zeros(2, np.float32))


def safepix_bin():
    return os.environ.get("SAFEPIX_BIN")


@unittest.skipUnless(safepix_bin(), "SAFEPIX_BIN is not set: the collect comparison needs the binary (scripts/test.sh sets it)")
class SameAsCollect(unittest.TestCase):
    """A seed gives the episode `safepix collect` records under that episode seed."""

    def collected(self, tmp, env, policy, extra=()):
        out = Path(tmp) / f"{env}.mcap"
        subprocess.run([safepix_bin(), "collect", "--env", env, "--policy", policy, "--episodes", "2",
                        "--actors", "1", "--seed", "5", "--out", str(out), *extra],
                       check=True, capture_output=True, timeout=300)
        from mcap.reader import make_reader
        from mcap_protobuf.decoder import DecoderFactory
        with open(out, "rb") as f:
            frames = [np.frombuffer(m.data, np.uint8).reshape(64, 64, 3)
                      for _, _, _, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/camera/rgb"])]
        steps, episodes = [], {}
        with open(out, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages(topics=["/episode/step", "/episode/summary"]):
                record = json.loads(message.data)
                (steps.append(record) if channel.topic == "/episode/step" else episodes.__setitem__(record["episode"], record))
        return frames, steps, episodes

    def replay(self, name, frames, steps, episodes, repeat):
        env = SafepixEnv(name)
        compared = 0
        for frame, step in zip(frames, steps):
            e = episodes[step["episode"]]
            if step["step"] == 0:
                seed = _core.derive_seed(_core.derive_seed(5, [e["actor_id"], e["incarnation"]]), [e["env_index"], e["actor_episode"]])
                obs, _ = env.reset(seed=seed)
                self.assertTrue(np.array_equal(obs, frame), f"{name}: reset frame of episode {step['episode']}")
                continue
            reward, cost = np.float32(0), np.float32(0)
            for _ in range(repeat):
                obs, r, _, _, info = env.step(np.array(step["action"], np.float32))
                reward, cost = reward + np.float32(r), cost + np.float32(info["cost"])
            self.assertTrue(np.array_equal(obs, frame), f"{name}: frame {step['step']} of episode {step['episode']}")
            self.assertAlmostEqual(float(reward), step["reward"], places=5)
            self.assertAlmostEqual(float(cost), step["cost"], places=5)
            compared += 1
        return compared

    def test_navigation_episodes_are_collects(self):
        with tempfile.TemporaryDirectory() as tmp:
            frames, steps, episodes = self.collected(tmp, "navigation", "teacher", ["--run-to-horizon"])
            self.assertEqual(self.replay("navigation", frames, steps, episodes, 1), 200)

    def test_point_goal1_episodes_are_collects_at_its_action_repeat(self):
        # `collect` steps the Safety-Gym tasks at action repeat 2 (one
        # message per agent step); Python steps them once per call, as
        # Safety-Gymnasium does: two calls make one recorded step.
        with tempfile.TemporaryDirectory() as tmp:
            frames, steps, episodes = self.collected(tmp, "point-goal1", "random")
            self.assertEqual(self.replay("point-goal1", frames, steps, episodes, 2), 1000)


if __name__ == "__main__":
    unittest.main()
