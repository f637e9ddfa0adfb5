"""tests/conftest.py ProjectMemory, the fuzz tests' memory bound: it counts what the project
(and the protocol libraries it calls) allocated and still holds, not another thread's."""

from __future__ import annotations

import threading
import time
import tracemalloc

from drivers.mav import new_mav

from conftest import ProjectMemory


def test_counts_the_project_s_allocations_and_not_another_thread_s():
    other: list[bytearray] = []
    stop = threading.Event()

    def babble():  # another thread of this process, holding 4 MB of its own
        while not stop.is_set() and len(other) < 4000:
            other.append(bytearray(1000))
            time.sleep(0)

    mem = ProjectMemory()
    mem.start()
    th = threading.Thread(target=babble)
    th.start()
    kept = [new_mav(1, 1) for _ in range(300)]  # held by the project's code path (pymavlink objects)
    th.join(timeout=30)
    whole = tracemalloc.get_traced_memory()[0]
    growth = mem.stop()
    stop.set()
    assert len(other) == 4000 and whole > 4_000_000  # the process as a whole grew by the other's 4 MB
    assert 300_000 < growth < 3_000_000, growth  # 1.0 MB measured: ... the project's count by its own objects only
    del kept
