"""Live web viewer of a fitted scene (viser): ``voxfuse view RUN``; the training loop and the
stream can drive the same :class:`Viewer` with ``update_scene`` and ``add_history``.
Nothing in the core imports this package."""

from .server import FrameRecord, Viewer

__all__ = ["FrameRecord", "Viewer"]
