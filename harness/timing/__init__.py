"""Timing: the bench (latency and accuracy per variant x backend x threads), its plan (how much work per
backend), its rows (a row, its repeats pooled), the roofline (work per model, the machine's peak) and the frame
budget against the device profiles (``devices.toml``).

May import: the top-level utilities, ``backends``, ``workers``, ``gate``."""
