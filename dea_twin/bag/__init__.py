"""MCAP bags for the twin: ROS 2 compatible recording, reading, recovery and replay.

ROS-free (never imports rclpy): message definitions come from the files the ROS
wheels ship, CDR is encoded here or taken as bytes from the node. See
``msgs_doc/bag.md`` for the channels, metadata records and how to reproduce a run.
"""
