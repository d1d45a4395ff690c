"""``dea-twin record`` and ``dea-twin play``: our stand-ins for ``ros2 bag record/play``.

``record`` subscribes to the named topics with raw (CDR) subscriptions and
writes them with the bag package's writer (:class:`~dea_twin.bag.recorder.TopicRecorder`):
the same MCAP/rosbag2 layout as the twin's own recording. ``play`` republishes a
bag's ``voltage_cmd`` messages, as recorded bytes, with their original spacing
(scaled by ``--rate``), so a recorded command stream can drive a live twin.

rclpy is imported inside the command functions only.
"""
from __future__ import annotations

import math
import sys
import time

__all__ = ["add_commands"]


from ..cli_support import (fail as _fail, make_parents, nonnegative_float,  # noqa: E402
                           positive_float, positive_int, ros_args_option, ros_argv)


def _msg_class(type_name: str):
    import importlib
    parts = type_name.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise ValueError(f"cannot import message type {type_name!r}")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.msg"), parts[2])
    except (ImportError, AttributeError):
        raise ValueError(f"message type {type_name!r} is not installed") from None


def _qos_of(info) -> "object":
    from ..bag.writer import QosProfile
    q = info.qos_profile
    name = lambda p: str(getattr(p, "name", p)).lower()  # noqa: E731
    return QosProfile(reliability=name(q.reliability), durability=name(q.durability),
                      history=name(q.history), depth=int(q.depth))


# --- record -----------------------------------------------------------------------------
def _cmd_record(args) -> int:
    prog = "dea-twin record"
    out = args.output
    try:
        make_parents(out, "`-o`")
    except ValueError as exc:
        return _fail(prog, str(exc))
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from ..bag.recorder import TopicRecorder
    from .session import start_ros

    stop, finish = start_ros(["dea-twin-record", *ros_argv(args)])
    node = None
    rec = None
    missing: list[str] = []
    try:
        node = rclpy.create_node("dea_twin_recorder")
        wanted = [node.resolve_topic_name(t) for t in args.topics]
        rec = TopicRecorder(out, metadata_yaml=args.metadata_yaml)
        if rec.status.level == 2:
            return _fail(prog, rec.status.message)
        subs = {}
        count = [0]

        def make_cb(topic: str, type_name: str):
            def cb(data: bytes) -> None:
                rec.record_message(topic, type_name, data, time.time_ns())
                count[0] += 1
                if args.max_messages and count[0] >= args.max_messages:
                    stop.set()
            return cb

        def discover() -> None:
            types = dict(node.get_topic_names_and_types())
            for topic in wanted:
                if topic in subs or topic not in types:
                    continue
                type_name = types[topic][0]
                try:
                    cls = _msg_class(type_name)
                except ValueError as exc:
                    print(f"{prog}: skipping {topic}: {exc}", file=sys.stderr)
                    subs[topic] = None
                    continue
                pubs = node.get_publishers_info_by_topic(topic)
                offered = [_qos_of(p) for p in pubs]
                reliable = bool(offered) and all(q.reliability == "reliable" for q in offered)
                latched = bool(offered) and all(q.durability == "transient_local" for q in offered)
                qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                                 reliability=ReliabilityPolicy.RELIABLE if reliable
                                 else ReliabilityPolicy.BEST_EFFORT,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                                 else DurabilityPolicy.VOLATILE)
                rec.add_topic(topic, type_name, offered or ())
                subs[topic] = node.create_subscription(cls, topic, make_cb(topic, type_name), qos,
                                                       raw=True)
                print(f"{prog}: subscribed to {topic} [{type_name}]", file=sys.stderr, flush=True)

        executor = SingleThreadedExecutor()
        executor.add_node(node)
        print(f"{prog}: recording {len(wanted)} topic(s) into {out}; Ctrl-C to stop",
              file=sys.stderr, flush=True)
        t_end = time.monotonic() + args.duration if args.duration else math.inf
        next_discovery = 0.0
        while not stop.is_set() and time.monotonic() < t_end:
            now = time.monotonic()
            if now >= next_discovery and len(subs) < len(wanted):
                discover()
                next_discovery = now + 0.1
            executor.spin_once(timeout_sec=0.05)
            if rec.status.level == 2:
                break
        missing = [t for t in wanted if t not in subs]
    finally:
        if node is not None:
            node.destroy_node()
        status = rec.close() if rec is not None else None
        finish()
    if status is not None and status.level == 2:
        return _fail(prog, status.message, 1)
    wrote = f"wrote {status.flushed_messages} messages to {out}"
    if missing:   # a misspelt name or a publisher that never came: the bag lacks what was asked
        return _fail(prog, f"never saw {', '.join(missing)} (no publisher appeared while "
                           f"recording); {wrote}", 1)
    print(f"{prog}: {wrote}", file=sys.stderr)
    return 0


# --- play -------------------------------------------------------------------------------
def _play_topic(recorded: str, to: str | None, namespace: str) -> str:
    """Where ``play`` publishes: `to` if given (relative names resolve in the player's
    namespace); else, with a namespace (``--ros-args -r __ns:=/dea2``), the recorded
    topic's last name in that namespace; else the recorded name itself."""
    if to:
        return to
    if namespace and namespace != "/":
        return recorded.rstrip("/").rsplit("/", 1)[-1]
    return recorded


def _cmd_play(args) -> int:
    prog = "dea-twin play"
    from ..bag import contract as C
    from ..bag.reader import BagReadError, scan
    try:
        first = scan(args.bag)
    except BagReadError as exc:
        return _fail(prog, str(exc))
    topic = args.topic
    if topic is None:
        run = first.metadata_record(C.METADATA_NAME)
        import json
        if run is not None and "topics" in run:
            topic = json.loads(run["topics"]).get("command")
        if topic is None:
            cands = [c.topic for c in first.channels.values()
                     if c.type_name == C.COMMAND_TYPE and c.topic.endswith("voltage_cmd")]
            if len(cands) != 1:
                return _fail(prog, f"cannot tell which topic to play ({len(cands)} voltage_cmd "
                                   "topics); name it with --topic")
            topic = cands[0]
    ch = first.topic(topic)
    if ch is None:
        return _fail(prog, f"`--topic` {topic!r} is not in the bag (topics: "
                           f"{', '.join(c.topic for c in first.channels.values())})")
    try:
        cls = _msg_class(ch.type_name)
    except ValueError as exc:
        return _fail(prog, str(exc))
    msgs = sorted(scan(args.bag, keep_topics=[topic]).messages.get(topic, []),
                  key=lambda m: m[0])
    if not msgs:
        return _fail(prog, f"no messages on {topic} in {args.bag}")
    import rclpy
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from .session import start_ros

    stop, finish = start_ros(["dea-twin-play", *ros_argv(args)])
    node = None
    sent = 0
    try:
        node = rclpy.create_node("dea_twin_player")
        out_topic = _play_topic(topic, args.to, node.get_namespace())
        pub = node.create_publisher(cls, out_topic, QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.VOLATILE))
        if args.wait > 0:
            print(f"{prog}: waiting for a subscriber on {pub.topic_name}", file=sys.stderr,
                  flush=True)
            t_wait = time.monotonic() + args.wait
            while pub.get_subscription_count() == 0 and not stop.is_set():
                if time.monotonic() > t_wait:
                    return _fail(prog, f"no subscriber on {pub.topic_name} within {args.wait:g} s",
                                 1)
                stop.wait(0.01)
        t0_bag = msgs[0][0]
        t0 = time.monotonic()
        late_max = 0.0
        for log_ns, _, data in msgs:
            due = t0 + (log_ns - t0_bag) * 1e-9 / args.rate
            delay = due - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
            if stop.is_set():
                break
            late_max = max(late_max, time.monotonic() - due)
            pub.publish(bytes(data))
            sent += 1
        # a reliable writer retransmits only while it exists: wait for the readers' acks
        # (a reader whose side of discovery was still catching up gets the early ones now)
        from rclpy.duration import Duration
        acked = pub.wait_for_all_acked(Duration(seconds=5.0))
        if not acked:
            print(f"{prog}: not every subscriber acknowledged every message within 5 s",
                  file=sys.stderr)
        span = (msgs[-1][0] - t0_bag) * 1e-9
        print(f"{prog}: sent {sent} of {len(msgs)} messages from {topic} on {pub.topic_name} "
              f"over {span / args.rate:.3f} s (rate {args.rate:g}x, latest "
              f"{1e3 * late_max:.2f} ms late)", file=sys.stderr)
    finally:
        if node is not None:
            node.destroy_node()
        finish()
    return 0


def add_commands(sub) -> None:
    """Register ``record`` and ``play``."""
    r = sub.add_parser("record", help="record ROS 2 topics into an MCAP bag",
                       description="Subscribe to TOPIC... (raw CDR) and write them into an MCAP "
                                   "bag with the rosbag2 layout, like `ros2 bag record`. Topics "
                                   "are picked up when they appear; Ctrl-C or SIGTERM ends the "
                                   "recording and completes the file. Exits with status 1 "
                                   "when a named topic never appeared (the file is still "
                                   "complete, with the topics that did).")
    r.add_argument("-o", "--output", required=True, metavar="FILE.mcap")
    r.add_argument("topics", nargs="+", metavar="TOPIC")
    r.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="stop after S seconds (default: until Ctrl-C)")
    r.add_argument("--max-messages", type=positive_int, default=None, metavar="N",
                   help="stop after N messages")
    r.add_argument("--metadata-yaml", action="store_true",
                   help="also write metadata.yaml beside the file (rosbag2 folder layout)")
    ros_args_option(r)
    r.set_defaults(func=_cmd_record)

    p = sub.add_parser("play", help="republish a bag's voltage_cmd with its original timing",
                       description="Publish the recorded voltage_cmd messages of BAG (as "
                                   "recorded bytes) with their original spacing divided by "
                                   "--rate, after a subscriber is matched.")
    p.add_argument("bag", metavar="BAG")
    p.add_argument("--rate", type=positive_float, default=1.0, metavar="X",
                   help="speed factor (default 1)")
    p.add_argument("--topic", default=None, help="topic in the bag (default: its voltage_cmd)")
    p.add_argument("--to", default=None, metavar="TOPIC",
                   help="publish on this topic instead; a relative name resolves in the "
                        "player's namespace (default: the recorded topic's name, moved into "
                        "the namespace given with --ros-args -r __ns:=/NS, if any)")
    p.add_argument("--wait", type=nonnegative_float, default=10.0, metavar="S",
                   help="seconds to wait for a subscriber (0: do not wait; default 10)")
    ros_args_option(p)
    p.set_defaults(func=_cmd_play)
