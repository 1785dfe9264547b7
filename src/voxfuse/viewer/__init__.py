"""Live web viewer of a fitted scene (viser): ``voxfuse view RUN``; the training loop and the
stream can drive the same :class:`Viewer` with ``update_scene`` and ``add_history``.
Nothing in the core imports this package. ``Viewer`` is imported on first use, so that
``voxfuse.viewer.network`` (bind checks) can be imported without loading viser."""

__all__ = ["FrameRecord", "Viewer"]


def __getattr__(name: str):
    if name in __all__:
        from . import server

        return getattr(server, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
