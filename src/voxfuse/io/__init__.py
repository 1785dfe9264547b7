"""Readers that turn each capture format into one :class:`voxfuse.types.Capture`."""

from .formats import FORMATS, detect_format, load_capture

__all__ = ["FORMATS", "detect_format", "load_capture"]
