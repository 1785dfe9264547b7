"""What the reliability checks measured in this test session, for docs/reliability.md (see
tests/test_reliability.py): each check calls :func:`record` once it has passed."""

from __future__ import annotations

measured: dict[str, str] = {}


def record(test: str, text: str) -> None:
    """Keep the figure the check ``test`` ("module::function") measured."""
    measured[test] = text

