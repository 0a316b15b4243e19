"""Test-only helpers shared by the conftest files (not a test module)."""
