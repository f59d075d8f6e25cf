"""Calls that must not block: run in a thread, failed if still running after a while."""

import threading
import time
from collections.abc import Callable

import pytest


def raised_within(call: Callable, seconds: float, unblock: Callable[[], None] | None = None,
                  what: str = "the call") -> BaseException | None:
    """What ``call()`` raises (None if it returns), run in a daemon thread; fails the test if it is still running
    after ``seconds``, first calling ``unblock`` (for up to 10 s) so that the thread can end."""
    outcome: dict = {}

    def target():
        try:
            call()
        except BaseException as error:  # noqa: BLE001  (handed to the test)
            outcome["error"] = error

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(seconds)
    if thread.is_alive():
        deadline = time.monotonic() + 10
        while unblock is not None and thread.is_alive() and time.monotonic() < deadline:
            unblock()
            thread.join(0.1)
        pytest.fail(f"{what} was still waiting after {seconds} s")
    return outcome.get("error")
