"""The session file: MCAP in rosbag2's layout, written, read, scanned and recovered."""
