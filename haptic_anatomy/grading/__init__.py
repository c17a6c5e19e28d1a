"""Grading of recorded sessions: metrics, rubric, JSON, HTML and CSV reports."""
