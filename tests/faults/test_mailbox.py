"""The gain task's one-slot mailbox under two threads: no result is ever lost unseen."""

from __future__ import annotations

import sys
import threading

import pytest

from arsc_rt.runtime.tasks import GainOutcome, GainTask, Mailbox

N = 10_000


@pytest.fixture
def fast_switching():
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # hand the GIL over as often as possible: races show up
    yield
    sys.setswitchinterval(old)


def hammer(post, take) -> tuple[list[int], list[int]]:
    """A writer posts 1..N while a reader takes; returns (taken, replaced-before-taken)."""
    taken: list[int] = []
    replaced: list[int] = []
    done = threading.Event()

    def writer() -> None:
        for i in range(1, N + 1):
            old = post(i)
            if old is not None:
                replaced.append(old)
        done.set()

    def reader() -> None:
        while not done.is_set():
            item = take()
            if item is not None:
                taken.append(item)
        item = take()
        if item is not None:
            taken.append(item)

    threads = [threading.Thread(target=writer), threading.Thread(target=reader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    return taken, replaced


def test_every_posted_result_is_taken_or_replaced_by_a_newer_one(fast_switching):
    box = Mailbox()
    taken, replaced = hammer(box.post, box.take)
    # Each of the N results was either collected or overwritten by a newer one before anyone
    # took it: none vanished (a read-then-clear racing a write loses the write).
    assert sorted(taken + replaced) == list(range(1, N + 1))
    assert taken == sorted(taken)  # never an older result after a newer one
    assert taken[-1] == N  # the newest result is always delivered


def test_a_racy_read_then_clear_mailbox_is_caught_by_the_same_check():
    """The check above can fail: an unlocked read-then-clear loses a result posted in between.

    The interleaving is forced (the writer posts while the reader is between its read and its
    clear), so this shows deterministically what the hammering above looks for.
    """
    in_window, posted = threading.Event(), threading.Event()

    class Racy:
        item = None

        def post(self, item):
            old, self.item = self.item, item
            return old

        def take(self):
            item = self.item
            if item == 1:  # open the window once
                in_window.set()
                posted.wait(5)
            self.item = None
            return item

    box = Racy()
    replaced: list[int] = []
    box.post(1)

    def writer() -> None:
        in_window.wait(5)
        old = box.post(2)
        if old is not None:
            replaced.append(old)
        posted.set()

    t = threading.Thread(target=writer)
    t.start()
    taken = [box.take()]
    t.join(5)
    rest = box.take()
    if rest is not None:
        taken.append(rest)
    # Result 2 was neither taken nor replaced: lost. (The locked Mailbox serialises the two.)
    assert sorted(taken + replaced) != [1, 2]
    assert 2 not in taken


def test_the_gain_task_collects_through_the_locked_mailbox(fast_switching):
    task = GainTask(lambda request: request, budget_s=1.0, control_period_s=0.1)
    taken, replaced = hammer(
        lambda i: task._mailbox.post(GainOutcome(i, i, 0.0)),
        lambda: (lambda o: None if o is None else o.step_index)(task.collect(0)),
    )
    assert sorted(taken + [r.step_index for r in replaced]) == list(range(1, N + 1))
