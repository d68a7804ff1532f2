"""Bench jobs on the device hosts of a Ray cluster (``jobs``), bringing up its nodes (``nodes``), and the
nightly's per-device steps: bench here or on a cluster, then the regression check (``per_device``).

May import: everything below the commands except ``report``, ``video`` and ``pipeline``."""
