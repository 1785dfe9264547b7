"""Simulated captures (the demo's procedural scene; mesh-based simulation comes later)."""
