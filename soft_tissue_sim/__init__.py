"""Soft-tissue simulation: model building from CT/MRI labels or meshes, mass-spring physics.

A plain numpy library (no ROS import); the ROS nodes are thin adapters over it.
"""

__version__ = '0.1.0'
