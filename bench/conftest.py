"""Benchmarks share the test suite's device fixtures (run: python -m pytest bench/)."""

from tests.conftest import backend_device, device  # noqa: F401
