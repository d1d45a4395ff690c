"""Fuzzed bags: truncation, bit flips in chunks and summary, duplicated/missing records,
wrong schemas, and a bag of another program.

``bag info``, ``replay``, ``view`` and ``bag recover`` must give a clear one-line error (exit
status 2; replay 1 on a mismatch) or read what is readable -- never a traceback, never hang
(each call runs under a 30 s alarm), never change their input. A bag cut short anywhere must
still replay bit for bit up to its last complete chunk, and ``bag recover`` of any input must
give a complete bag holding every message the scan could read.

Derandomized Hypothesis with bounded examples; ``DEA_TWIN_FUZZ=nightly`` scales them.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import signal
import struct
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st
from support.fuzzing import fuzz

from dea_twin.bag.reader import BagReadError, recover, scan
from dea_twin.bag.replay import ReplayError, replay

MAGIC = b"\x89MCAP0\r\n"
OP_CHUNK, OP_DATA_END, OP_FOOTER, OP_SCHEMA, OP_CHANNEL = 0x06, 0x0F, 0x02, 0x03, 0x04
ALARM_S = 30


class Hang(Exception):
    pass


@contextlib.contextmanager
def deadline(seconds: float = ALARM_S):
    """Raise Hang in this (main) thread if the block takes longer than `seconds`."""
    def on_alarm(signum, frame):
        raise Hang(f"no answer within {seconds} s")
    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@pytest.fixture(scope="module")
def good_bag(tmp_path_factory) -> bytes:
    """A small twin recording with several chunks (4 KiB chunks)."""
    from support.synth import write_synthetic_run
    path = tmp_path_factory.mktemp("fb") / "good.mcap"
    run = write_synthetic_run(path, n_steps=3000, publish_every=20, diagnostics_every=1000,
                              commands=[(100, 2000.0), (900, 3500.0), (1700, 500.0),
                                        (2500, 3000.0)], chunk_size=4096)
    assert run.status.level == 0, run.status
    data = path.read_bytes()
    assert sum(1 for op, _, _ in records(data) if op == OP_CHUNK) >= 4
    return data


def records(data: bytes):
    """(opcode, start, end) of every record after the leading magic, as far as they parse."""
    pos = len(MAGIC)
    while pos + 9 <= len(data):
        op = data[pos]
        (n,) = struct.unpack_from("<Q", data, pos + 1)
        end = pos + 9 + n
        if end > len(data):
            return
        yield op, pos, end
        pos = end
        if op == OP_FOOTER:
            return


def _cli(argv) -> tuple[int, str]:
    from dea_twin.cli import main
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(list(argv))
        except SystemExit as exc:
            rc = exc.code if isinstance(exc.code, int) else 2
    return rc, err.getvalue()


def check_tools(path: Path, *, view: bool = True) -> dict:
    """Run info, replay, recover (and view) on `path`: clear results, input untouched."""
    before = hashlib.sha256(path.read_bytes()).hexdigest()
    out = {}
    cmds = {"info": ["bag", "info", str(path)], "replay": ["replay", str(path)],
            "recover": ["bag", "recover", str(path), str(path.with_name("rec.mcap"))]}
    if view:
        cmds["view"] = ["view", str(path), "-o", str(path.with_name("v.rrd"))]
    for name, argv in cmds.items():
        with deadline():
            rc, err = _cli(argv)
        assert "Traceback" not in err, (name, err)
        assert rc in ((0, 1, 2) if name == "replay" else (0, 2)), (name, rc, err)
        if rc != 0:
            errors = [ln for ln in err.splitlines() if ": error: " in ln]
            if rc == 2:
                assert len(errors) == 1 and errors[0].startswith("dea-twin"), (name, err)
        out[name] = rc
    assert hashlib.sha256(path.read_bytes()).hexdigest() == before, "a tool changed its input"
    return out


def check_recover(path: Path) -> None:
    """recover gives a complete bag with every message that the scan of the input reads."""
    dst = path.with_name("recovered.mcap")
    try:
        with deadline():
            first = scan(path)
            res, n = recover(path, dst)
    except BagReadError:
        return
    assert n == first.message_count
    again = scan(dst)
    assert again.complete, again.error
    assert again.message_count == n
    assert {c.topic for c in again.channels.values() if c.count} == \
        {c.topic for c in first.channels.values() if c.count}


# --- truncation ---------------------------------------------------------------------------
@fuzz(50)
@given(st.data())
def test_fuzz_truncated_bag_replays_up_to_the_last_complete_chunk(tmp_path_factory, good_bag, data):
    cut = data.draw(st.integers(0, len(good_bag) - 1))
    path = tmp_path_factory.mktemp("tr") / "cut.mcap"
    path.write_bytes(good_bag[:cut])
    try:
        with deadline():
            rep = replay(path, "twin")
    except (BagReadError, ReplayError) as exc:
        assert "\n" not in str(exc)
    else:
        assert rep["bitwise_equal"], rep   # what is readable replays bit for bit
        assert not rep["complete"] or cut >= len(good_bag) - 8
    check_recover(path)


@fuzz(12)
@given(st.data())
def test_fuzz_truncated_bag_through_every_command(tmp_path_factory, good_bag, data):
    cut = data.draw(st.integers(0, len(good_bag) - 1))
    path = tmp_path_factory.mktemp("trc") / "cut.mcap"
    path.write_bytes(good_bag[:cut])
    check_tools(path)


# --- bit flips ---------------------------------------------------------------------------
@st.composite
def flips(draw, bag: bytes):
    recs = list(records(bag))
    chunks = [(s, e) for op, s, e in recs if op == OP_CHUNK]
    data_end = next(s for op, s, e in recs if op == OP_DATA_END)
    where = draw(st.sampled_from(["chunk", "summary", "header", "anywhere"]))
    if where == "chunk":
        s, e = draw(st.sampled_from(chunks))
    elif where == "summary":
        s, e = data_end, len(bag)
    elif where == "header":
        s, e = 0, chunks[0][0]
    else:
        s, e = 0, len(bag)
    n = draw(st.integers(1, 4))
    return [(draw(st.integers(s, e - 1)), 1 << draw(st.integers(0, 7))) for _ in range(n)]


@fuzz(80)
@given(st.data())
def test_fuzz_bit_flips_never_crash_and_recover_what_is_readable(tmp_path_factory, good_bag, data):
    buf = bytearray(good_bag)
    for pos, bit in data.draw(flips(good_bag)):
        buf[pos] ^= bit
    path = tmp_path_factory.mktemp("bf") / "flip.mcap"
    path.write_bytes(bytes(buf))
    try:
        with deadline():
            rep = replay(path, "twin")
    except (BagReadError, ReplayError) as exc:
        assert "\n" not in str(exc)
    else:
        # a flip in a chunk is caught by its CRC; one outside the chunks (the run metadata)
        # by the data-section CRC, and a mismatch it causes must be blamed on the damage
        assert rep["bitwise_equal"] or any("fails a CRC" in n for n in rep["notes"]), rep
    check_recover(path)


def test_flipped_run_metadata_is_blamed_on_the_damage(tmp_path, good_bag):
    """Regression: a flip in the `dea_twin` metadata record (found by the fuzz above, x10)
    gave a bare MISMATCH, as if the twin were not deterministic."""
    buf = bytearray(good_bag)
    at = good_bag.index(b"0x1.a36e2eb1c432dp-14") + 5     # inside dt_s
    buf[at] ^= 1
    path = tmp_path / "meta.mcap"
    path.write_bytes(bytes(buf))
    rep = replay(path, "twin")
    assert not rep["bitwise_equal"]
    assert any("fails a CRC" in n for n in rep["notes"]), rep["notes"]


@fuzz(12)
@given(st.data())
def test_fuzz_bit_flips_through_every_command(tmp_path_factory, good_bag, data):
    buf = bytearray(good_bag)
    for pos, bit in data.draw(flips(good_bag)):
        buf[pos] ^= bit
    path = tmp_path_factory.mktemp("bfc") / "flip.mcap"
    path.write_bytes(bytes(buf))
    check_tools(path)


# --- duplicated / missing records --------------------------------------------------------
@fuzz(50)
@given(st.data())
def test_fuzz_duplicated_and_missing_records(tmp_path_factory, good_bag, data):
    recs = list(records(good_bag))
    parts = [good_bag[:len(MAGIC)]] + [good_bag[s:e] for _, s, e in recs]
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(1, len(parts) - 1))
        action = data.draw(st.sampled_from(["drop", "dup", "swap"]))
        if action == "drop":
            del parts[i]
        elif action == "dup":
            parts.insert(i, parts[i])
        elif i + 1 < len(parts):
            parts[i], parts[i + 1] = parts[i + 1], parts[i]
    path = tmp_path_factory.mktemp("dm") / "edit.mcap"
    path.write_bytes(b"".join(parts))
    try:
        with deadline():
            rep = replay(path, "twin")
    except (BagReadError, ReplayError) as exc:
        assert "\n" not in str(exc)
    else:
        assert isinstance(rep["bitwise_equal"], bool)
    check_recover(path)
    if data.draw(st.integers(0, 3)) == 0:
        check_tools(path, view=False)


# --- wrong schemas, another program's bag ------------------------------------------------
def _foreign_bag(path: Path, kind: str) -> None:
    """Bags that the twin did not write, made with the mcap library directly."""
    from mcap.writer import Writer
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="" if kind != "ros2-junk" else "ros2", library="another-program")
        if kind == "json":
            sid = w.register_schema("Pose", "jsonschema", b'{"type":"object"}')
            cid = w.register_channel("/pose", "json", sid)
            for i in range(50):
                w.add_message(cid, i * 1000, b'{"x": %d}' % i, i * 1000)
        elif kind == "ros2-junk":   # ros2 profile, a state topic with garbage payloads
            sid = w.register_schema("sensor_msgs/msg/JointState", "ros2msg", b"garbage text")
            cid = w.register_channel("/dea/state", "cdr", sid)
            for i in range(50):
                w.add_message(cid, i * 1000, bytes([i]) * (i % 13), i * 1000)
            w.add_metadata("dea_twin", {"dt_ns": "oops", "epoch_ns": "-1"})
        elif kind == "empty":
            pass
        elif kind == "no-schema":
            cid = w.register_channel("/x", "cdr", 0)
            w.add_message(cid, 0, b"\x00\x01\x00\x00", 0)
        w.finish()


@pytest.mark.parametrize("kind", ["json", "ros2-junk", "empty", "no-schema"])
def test_bag_of_another_program(tmp_path, kind):
    path = tmp_path / f"{kind}.mcap"
    _foreign_bag(path, kind)
    rcs = check_tools(path)
    assert rcs["info"] == 0 and rcs["recover"] == 0
    assert rcs["replay"] == 2 and rcs["view"] == 2   # nothing to replay or view: one line
    check_recover(path)


@fuzz(30)
@given(st.data())
def test_fuzz_wrong_schema_and_payload_on_twin_topics(tmp_path_factory, good_bag, data):
    """A twin bag whose schema texts or message payloads were replaced (same lengths)."""
    buf = bytearray(good_bag)
    recs = list(records(good_bag))
    schemas = [(s, e) for op, s, e in recs if op == OP_SCHEMA]
    s, e = data.draw(st.sampled_from(schemas))
    body = data.draw(st.binary(min_size=1, max_size=32))
    at = data.draw(st.integers(s + 9, e - 1))
    buf[at:at + len(body)] = body[:max(0, e - at)]
    path = tmp_path_factory.mktemp("ws") / "schema.mcap"
    path.write_bytes(bytes(buf[:len(good_bag)]))
    check_tools(path, view=data.draw(st.booleans()))
    check_recover(path)


def test_damaged_epoch_is_refused_not_replayed_for_ever(tmp_path, good_bag):
    """Regression (x10 bit-flip fuzz): a flip in `epoch_ns` of the run metadata put the
    states 1e13 steps away; replay tried to allocate 72.8 TiB (and would have run for years)."""
    buf = bytearray(good_bag)
    at = good_bag.index(b"1700000000000000000")
    buf[at + 1] ^= 1                                  # 1700... -> 1600...: 1e17 ns earlier
    path = tmp_path / "epoch.mcap"
    path.write_bytes(bytes(buf))
    with deadline(30):
        with pytest.raises(ReplayError, match="looks damaged"):
            replay(path, "twin")
    rc, err = _cli(["replay", str(path)])
    assert rc == 2 and "looks damaged" in err


def test_recover_never_overwrites_its_input(tmp_path, good_bag):
    path = tmp_path / "in.mcap"
    path.write_bytes(good_bag[: len(good_bag) // 2])
    link = tmp_path / "link.mcap"
    link.symlink_to(path)
    for out in (path, link):
        rc, err = _cli(["bag", "recover", str(path), str(out)])
        assert rc == 2 and "must differ" in err, err
    assert path.read_bytes() == good_bag[: len(good_bag) // 2]
