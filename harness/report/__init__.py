"""Reports rendered from a run's stored record: ``report.json`` / ``.md`` / ``.html`` (``write``), the tables
(``gate_tables``, ``sections``, ``baselines``, ``video``) and the plots (``plots``, matplotlib's Agg canvas).

May import: the top-level utilities, ``gate``. Reports read data; they measure nothing."""
