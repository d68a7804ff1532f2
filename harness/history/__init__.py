"""The run history: one store for SQLite and PostgreSQL chosen by URL (``store``, ``database``, versioned
``migrations``), the regression check of a run against its stored baseline (``regression``, ``findings``), and a
run's latency noise (``noise``).

May import: the top-level utilities, ``gate``."""
