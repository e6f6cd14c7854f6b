"""Helpers shared by the test modules (tests/ is on the path: pyproject pythonpath)."""
