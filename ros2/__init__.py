"""ROS 2 for the emulator: a run as a ROS 2 bag (``formation bag``) and a live bridge that publishes
a running formation the way rmw_zenoh does (``formation ros2``); docs/ros2.md."""
