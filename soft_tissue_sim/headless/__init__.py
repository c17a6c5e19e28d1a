"""Headless runs: tool trajectories and the offline simulation command."""
