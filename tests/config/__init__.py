"""Test package (importable as ``tests`` from the repository root)."""
