"""`xpoint.data.prefetch`: the same items in the same order, errors where they happened, and a
reader that stops with its caller."""

from __future__ import annotations

import threading
import time

import pytest

from xpoint.data.prefetch import prefetch


def test_same_items_in_order() -> None:
    assert list(prefetch(range(100), depth=3)) == list(range(100))
    assert list(prefetch([], depth=2)) == []


def test_depth_zero_and_switch_off_run_inline(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[str] = []

    def items():
        seen.append(threading.current_thread().name)
        yield 1

    assert list(prefetch(items(), depth=0)) == [1]
    monkeypatch.setenv("XPOINT_PREFETCH", "0")
    assert list(prefetch(items(), depth=2)) == [1]
    assert seen == [threading.current_thread().name] * 2


def test_reads_on_another_thread_ahead_of_the_caller() -> None:
    read: list[int] = []
    names: set[str] = set()

    def items():
        for i in range(5):
            names.add(threading.current_thread().name)
            read.append(i)
            yield i

    it = prefetch(items(), depth=2)
    assert next(it) == 0
    deadline = time.monotonic() + 5
    while len(read) < 3 and time.monotonic() < deadline:  # 1 and 2 wait in the queue
        time.sleep(0.01)
    assert read[:3] == [0, 1, 2]
    assert list(it) == [1, 2, 3, 4]
    assert names == {"xpoint-prefetch"}


def test_an_error_is_raised_in_the_caller_after_the_good_items() -> None:
    def items():
        yield 1
        yield 2
        raise ValueError("shape 3 is broken")

    got = []
    with pytest.raises(ValueError, match="shape 3 is broken"):
        for item in prefetch(items(), depth=4):
            got.append(item)
    assert got == [1, 2]


def test_a_caller_that_stops_early_stops_the_reader() -> None:
    read: list[int] = []

    def items():
        for i in range(10_000):
            read.append(i)
            yield i

    it = prefetch(items(), depth=2)
    assert next(it) == 0
    it.close()  # what a `break` out of a for loop over a generator does
    before = len(read)
    time.sleep(0.3)
    assert len(read) == before <= 4
    assert not any(t.name == "xpoint-prefetch" and t.is_alive() for t in threading.enumerate())


def test_idle_work_runs_in_the_caller_while_the_reader_is_behind() -> None:
    done: list[str] = []
    budget = [3]

    def slow():
        for i in range(3):
            time.sleep(0.05)
            yield i

    def idle() -> bool:
        done.append(threading.current_thread().name)
        if budget[0] == 0:
            return False
        budget[0] -= 1
        return True

    assert list(prefetch(slow(), depth=2, idle=idle)) == [0, 1, 2]
    assert budget[0] == 0  # all three units of idle work ran
    assert set(done) == {threading.current_thread().name}
