"""Helpers shared by tests (external programs driven as subprocesses)."""
