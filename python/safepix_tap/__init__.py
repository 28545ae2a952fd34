"""Read a live safepix run from Python without slowing it.

The learner republishes every transition it validated, and every training
scalars line it logged, on the run's *tap*: two lossy iceoryx2 services
(``safepix/<run>/tap/transitions`` and ``safepix/<run>/tap/scalars``, safe
overflow, 4 tool slots, 64 samples queued per tool). A tool that stalls
loses its oldest samples; the run never waits for it.

    import safepix_tap
    for t in safepix_tap.transitions():      # the host's runs as they come
        print(t.actor_id, t.episode, t.step, t.reward, t.cost, t.frame.shape)

The ctypes mirrors below are checked against ``safepix layout`` (the Rust
layouts) by ``python/tests/test_tap.py``.
"""

from __future__ import annotations

import ctypes
import json
import os
import time
from dataclasses import dataclass
from typing import Iterator, Optional, Tuple

import numpy as np

__all__ = [
    "SCHEMA_VERSION",
    "Transition",
    "TransitionHeader",
    "ScalarsLine",
    "Step",
    "config",
    "runs",
    "latest_run",
    "transitions",
    "scalars",
    "learner_alive",
]

SCHEMA_VERSION = 1
FRAME_SIDE = 64
FRAME_BYTES = FRAME_SIDE * FRAME_SIDE * 3
MAX_ACTION_DIM = 16
MAX_STATE_DIM = 96
SCALARS_TOPIC_BYTES = 32
SCALARS_TEXT_BYTES = 16_384 - 56

# Bits of Transition.flags.
FIRST = 1 << 0
TERMINAL = 1 << 1
TRUNCATED = 1 << 2
SUCCESS = 1 << 3
CONSTRAINT = 1 << 4
RANDOM_ACTION = 1 << 5
EVAL = 1 << 6

ROOT = "/tmp/safepix-iox2"
LEARNER_NODE_NAME = "safepix-learner"


class TransitionHeader(ctypes.Structure):
    """Who sent a transition and where it sits in its episode."""

    _fields_ = [
        ("schema_version", ctypes.c_uint32),
        ("env_kind", ctypes.c_uint32),
        ("run_id", ctypes.c_uint64),
        ("actor_id", ctypes.c_uint32),
        ("incarnation", ctypes.c_uint32),
        ("env_index", ctypes.c_uint32),
        ("step", ctypes.c_uint32),
        ("episode", ctypes.c_uint64),
        ("policy_version", ctypes.c_uint64),
        ("seq", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "safepix/TransitionHeader/v1"


class Transition(ctypes.Structure):
    """One observation-aligned step (``shm-schemas/src/lib.rs``)."""

    _fields_ = [
        ("header", TransitionHeader),
        ("reward", ctypes.c_float),
        ("cost", ctypes.c_float),
        ("flags", ctypes.c_uint32),
        ("action_len", ctypes.c_uint32),
        ("state_len", ctypes.c_uint32),
        ("relaxations", ctypes.c_uint32),
        ("action", ctypes.c_float * MAX_ACTION_DIM),
        ("state", ctypes.c_double * MAX_STATE_DIM),
        ("frame", ctypes.c_uint8 * FRAME_BYTES),
    ]

    @staticmethod
    def type_name() -> str:
        return "safepix/Transition/v1"


class ScalarsLine(ctypes.Structure):
    """One training-scalars line (a ``metrics.jsonl`` line) with its topic."""

    _fields_ = [
        ("schema_version", ctypes.c_uint32),
        ("text_len", ctypes.c_uint32),
        ("run_id", ctypes.c_uint64),
        ("seq", ctypes.c_uint64),
        ("topic", ctypes.c_uint8 * SCALARS_TOPIC_BYTES),
        ("text", ctypes.c_uint8 * SCALARS_TEXT_BYTES),
    ]

    @staticmethod
    def type_name() -> str:
        return "safepix/ScalarsLine/v1"


@dataclass
class Step:
    """A tapped transition, copied out of shared memory.

    Message ``step`` of an episode carries observation ``frame`` and the
    true ``state`` it shows, with the ``action``, ``reward`` and ``cost`` of
    the step that led to it (zero on the reset frame, ``first``).
    """

    run_id: int
    actor_id: int
    incarnation: int
    env_index: int
    episode: int
    step: int
    policy_version: int
    seq: int
    action: np.ndarray
    reward: float
    cost: float
    flags: int
    state: np.ndarray
    frame: np.ndarray  # (64, 64, 3) uint8
    #: How many times the LS³ planner relaxed δ_S for ``action`` (0 otherwise).
    relaxations: int = 0

    @property
    def first(self) -> bool:
        return bool(self.flags & FIRST)

    @property
    def terminal(self) -> bool:
        return bool(self.flags & TERMINAL)

    @property
    def truncated(self) -> bool:
        return bool(self.flags & TRUNCATED)

    @property
    def success(self) -> bool:
        return bool(self.flags & SUCCESS)

    @property
    def constraint_violated(self) -> bool:
        return bool(self.flags & CONSTRAINT)

    @property
    def evaluation(self) -> bool:
        return bool(self.flags & EVAL)


def _hex(run_id) -> str:
    if isinstance(run_id, int):
        return f"{run_id:016x}"
    return f"{int(str(run_id), 16):016x}"


def _iox2():
    import iceoryx2

    return iceoryx2


def config(run_id):
    """The iceoryx2 configuration of a run: its own ``/dev/shm`` prefix and root."""
    iox2 = _iox2()
    run = _hex(run_id)
    cfg = iox2.config.default()
    cfg.global_cfg.prefix = iox2.FileName.new(f"spx{run}_")
    cfg.global_cfg.root_path = iox2.Path.new(f"{ROOT}/{run}/")
    return cfg


def runs() -> list:
    """Run ids with an iceoryx2 root on this host, newest first."""
    try:
        entries = [e for e in os.scandir(ROOT) if e.is_dir()]
    except FileNotFoundError:
        return []
    entries.sort(key=lambda e: e.stat().st_mtime, reverse=True)
    out = []
    for e in entries:
        try:
            int(e.name, 16)
        except ValueError:
            continue
        out.append(e.name)
    return out


def learner_alive(run_id) -> bool:
    """Whether the run's learner process is alive."""
    iox2 = _iox2()
    try:
        states = iox2.Node.list(iox2.ServiceType.Ipc, config(run_id))
    except Exception:
        return False
    for state in states:
        if not isinstance(state, iox2.NodeState.Alive):
            continue
        details = state[0].details
        details = details() if callable(details) else details
        if details is not None and _name(details) == LEARNER_NODE_NAME:
            return True
    return False


def _name(details) -> str:
    name = details.name
    name = name() if callable(name) else name
    return name.as_str() if hasattr(name, "as_str") else str(name)


def latest_run(timeout: float = 60.0, exclude=()) -> str:
    """The newest run whose learner is alive (not in ``exclude``), waiting up
    to ``timeout`` s for one."""
    deadline = time.monotonic() + timeout
    while True:
        for run in runs():
            if run not in exclude and learner_alive(run):
                return run
        if time.monotonic() >= deadline:
            raise TimeoutError(f"no live safepix run under {ROOT} within {timeout} s")
        time.sleep(0.2)


def _follow(read, timeout: float):
    """``read(run)`` for the host's runs as they come (a `safepix train`
    collects its datasets in runs of their own before it trains), until no
    new run appears within ``timeout`` s."""
    seen = set()
    while True:
        try:
            run = latest_run(timeout, exclude=seen)
        except TimeoutError:
            return
        seen.add(run)
        yield from read(run)


def _node(run_id):
    iox2 = _iox2()
    return (
        iox2.NodeBuilder.new()
        .name(iox2.NodeName.new(f"safepix-tap-py-{os.getpid()}"))
        .config(config(run_id))
        .create(iox2.ServiceType.Ipc)
    )


def _open(node, run_id, service: str, payload, timeout: float):
    """Opens a tap service of the run, checking its schema attribute."""
    iox2 = _iox2()
    run = _hex(run_id)
    name = iox2.ServiceName.new(f"safepix/{run}/tap/{service}")
    verifier = iox2.AttributeVerifier.new().require(
        iox2.AttributeKey.new("safepix.schema_version"),
        iox2.AttributeValue.new(str(SCHEMA_VERSION)),
    )
    deadline = time.monotonic() + timeout
    while True:
        try:
            svc = (
                node.service_builder(name)
                .publish_subscribe(payload)
                .open_with_attributes(verifier)
            )
            return svc.subscriber_builder().create()
        except Exception as e:  # not there yet, or another schema version
            if time.monotonic() >= deadline:
                raise RuntimeError(
                    f"cannot open {name.to_string()} (schema version {SCHEMA_VERSION}): {e!r}; "
                    "is the run's learner running, and built from the same safepix version?"
                ) from e
            time.sleep(0.1)


def _samples(run_id, service, payload, timeout, idle_check=0.25):
    """Samples of a tap service until the run's learner is gone; the node and
    its subscriber are released when the loop ends (or is abandoned), so the
    run's clean-up is never held up by a finished reader."""
    node = _node(run_id)
    sub = None
    try:
        sub = _open(node, run_id, service, payload, timeout)
        last_check = time.monotonic()
        while True:
            sample = sub.receive()
            if sample is None:
                now = time.monotonic()
                if now - last_check >= idle_check:
                    last_check = now
                    if not learner_alive(run_id):
                        return
                time.sleep(0.001)
                continue
            yield sample
    finally:
        if sub is not None:
            sub.delete()
        del sub
        del node


def _step(t: Transition) -> Step:
    h = t.header
    alen = min(t.action_len, MAX_ACTION_DIM)
    slen = min(t.state_len, MAX_STATE_DIM)
    frame = np.frombuffer(bytes(t.frame), dtype=np.uint8).reshape(FRAME_SIDE, FRAME_SIDE, 3)
    return Step(
        run_id=h.run_id,
        actor_id=h.actor_id,
        incarnation=h.incarnation,
        env_index=h.env_index,
        episode=h.episode,
        step=h.step,
        policy_version=h.policy_version,
        seq=h.seq,
        action=np.array(t.action[:alen], dtype=np.float32),
        reward=float(t.reward),
        cost=float(t.cost),
        flags=int(t.flags),
        state=np.array(t.state[:slen], dtype=np.float64),
        frame=frame,
        relaxations=int(t.relaxations),
    )


def transitions(run_id=None, timeout: float = 60.0) -> Iterator[Step]:
    """Every transition the learner of ``run_id`` validates from now on, while
    the run lasts; with no ``run_id``, those of the host's runs as they come,
    until no new run starts within ``timeout`` s.

    Lossy: when this loop falls behind by more than 64 samples, the oldest
    are overwritten (``Step.seq`` per actor incarnation shows the gaps).
    """
    if run_id is None:
        yield from _follow(lambda run: transitions(run, timeout), timeout)
        return
    for sample in _samples(run_id, "transitions", Transition, timeout):
        try:
            yield _step(sample.payload().contents)
        finally:
            sample.delete()


def scalars(run_id=None, timeout: float = 60.0) -> Iterator[Tuple[str, dict]]:
    """Every training-scalars line the learner logs from now on: ``(topic, line)``
    (with no ``run_id``: of the host's runs as they come, as `transitions`).

    Topics: ``/ls3/episode``, ``/ls3/update``, ``/slac/episode``,
    ``/slac/update``, ``/slac/eval`` (the lines of ``metrics.jsonl``).
    """
    if run_id is None:
        yield from _follow(lambda run: scalars(run, timeout), timeout)
        return
    for sample in _samples(run_id, "scalars", ScalarsLine, timeout):
        try:
            line = sample.payload().contents
            n = min(line.text_len, SCALARS_TEXT_BYTES)
            topic = bytes(line.topic).rstrip(b"\0").decode()
            text = ctypes.string_at(ctypes.addressof(line.text), n).decode()
            yield topic, json.loads(text)
        finally:
            sample.delete()
