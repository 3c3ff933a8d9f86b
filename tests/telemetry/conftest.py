import threading

import pytest


@pytest.fixture
def in_thread():
    """Run ``poller(timeout_ms)`` in a background thread until the test ends (or ``stop()``)."""
    threads = []

    def start(poller, timeout_ms=20):
        stop = threading.Event()

        def loop():
            while not stop.is_set():
                poller(timeout_ms)

        thread = threading.Thread(target=loop, daemon=True)
        thread.start()
        threads.append((stop, thread))

        def halt():
            stop.set()
            thread.join(5)
            assert not thread.is_alive()

        return halt

    yield start
    for stop, thread in threads:
        stop.set()
        thread.join(5)
