"""Haptic device bridge: device poses to tool constraints, feedback to device wrenches."""
