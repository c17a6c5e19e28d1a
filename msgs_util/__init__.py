"""numpy <-> ROS 2 messages, MCAP recording and reading."""
