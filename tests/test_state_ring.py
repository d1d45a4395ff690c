"""The ring that carries an engine process's states to the node's sinks
(:class:`dea_twin.node.engine_process.StateRing`), without ROS: what goes in comes out in
order, a message never straddles the end, and a full ring refuses instead of overwriting."""
from __future__ import annotations

from dea_twin.node.engine_process import StateRing


def test_a_ring_gives_back_what_was_put_turn_after_turn_and_refuses_when_full():
    ring = StateRing.create(1000)
    try:
        # the child maps the same memory through the file descriptor it is given
        child = StateRing(ring.fd, 1000)
        sent = []
        for i in range(40):   # 40 states of 3 messages, 130 bytes each: five turns
            frames = [("state", bytes([i]) * 60), ("electrical", bytes([i + 1]) * 50),
                      ("other", b"x" * 20)]
            spans, end = child.put(frames)
            assert all(child.HEADER <= at and at + n <= child.HEADER + 1000
                       for _, at, n in spans), spans
            got = ring.take(spans, end)
            assert got == frames
            sent.append(end)
        assert sent == sorted(sent) and sent[-1] > 5 * 1000
        # the node reads nothing: the child fills the ring, then is refused, never overwrites
        held = []
        while (put := child.put([("state", b"y" * 300)])) is not None:
            held.append(put)
        assert 2 <= len(held) <= 3   # at most 1000 bytes unread, a turn's tail left unused
        # what it holds is intact, and once read the ring takes more
        for spans, end in held:
            assert ring.take(spans, end) == [("state", b"y" * 300)]
        assert child.put([("state", b"w" * 300)]) is not None
        assert child.put([("state", b"v" * 1001)]) is None   # larger than the ring
    finally:
        ring.close()
