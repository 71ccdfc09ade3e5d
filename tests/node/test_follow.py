"""node.loop.Follow: polls before it blocks, pauses polling while the CPU is not its own, and says so."""

import time

import pytest

from mr_hil.node import loop
from mr_hil.node.loop import Follow


class Peer:
    """ready(now, timeout): true at the `answer_at`-th look; records each look's timeout."""

    def __init__(self, answer_at: int):
        self.answer_at, self.looks = answer_at, []

    def __call__(self, now: float, timeout: float) -> bool:
        self.looks.append(timeout)
        return len(self.looks) >= self.answer_at


def test_it_polls_without_blocking_then_blocks_for_the_time_left():
    peer, told = Peer(answer_at=10**9), []
    follow = Follow(peer, lambda: 0.01, spin_s=0.002, polling=told.append)
    assert told == [True]
    assert follow.wait() is None  # the peer never answered: the timeout
    assert follow.lateness() >= 0.01
    polls = [t for t in peer.looks if t == 0.0]
    blocks = [t for t in peer.looks if t > 0.0]
    assert len(polls) > 1 and blocks and max(blocks) <= 0.01 - 0.002 + 1e-3  # blocked for what was left


def test_an_answer_within_the_poll_never_blocks():
    peer = Peer(answer_at=3)
    assert Follow(peer, lambda: 1.0, spin_s=0.5).wait() is not None
    assert peer.looks == [0.0, 0.0, 0.0]


def test_no_poll_blocks_at_once():
    peer, told = Peer(answer_at=1), []
    Follow(peer, lambda: 1.0, spin_s=0.0, polling=told.append).wait()
    assert peer.looks == [1.0] and told == [False]


def test_a_poll_without_the_cpu_pauses_polling_and_says_so(monkeypatch):
    """thread_time standing still while the wall clock runs: others had the CPU. Polling stops for
    SPIN_PAUSE_TICKS waits, then resumes, and `polling` hears both."""
    monkeypatch.setattr(loop, "SPIN_PAUSE_TICKS", 3)
    monkeypatch.setattr(loop.time, "thread_time", lambda: 0.0)
    told = []
    follow = Follow(Peer(answer_at=10**9), lambda: 0.005, spin_s=0.001, polling=told.append)
    follow.wait()
    assert told == [True, False] and follow.spin_pauses == 1
    for _ in range(3):
        peer = Peer(answer_at=1)
        follow.ready = peer
        follow.wait()
        assert peer.looks[0] > 0.0  # paused: blocks at once
    assert told == [True, False, True]  # polls again


def test_a_poll_that_had_the_cpu_goes_on_polling():
    told = []
    follow = Follow(Peer(answer_at=10**9), lambda: 0.003, spin_s=0.002, polling=told.append)
    started = time.thread_time()
    follow.wait()
    if time.thread_time() - started < 0.5 * 0.002:
        pytest.skip("this machine gave the poll too little CPU to judge")
    assert told == [True] and follow.spin_pauses == 0
