"""The observers: pure numpy, no I/O. ``paper`` is the literal reference of the paper."""
