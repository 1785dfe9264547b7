"""Streaming reconstruction: frame sources (a capture replay first), keyframe selection, mapping
over a window of keyframes plus a replay of older ones with a growing box, and the stream that
runs tracking and mapping side by side (``voxfuse stream``)."""
