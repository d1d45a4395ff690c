"""State and parameter observer (extended Kalman filter) of the KV-GM twin; ROS-free."""
