"""Tiny example entry points for laser_ros.comm (laser-talker, laser-listener)."""
