"""The gate: is a variant right? References (the float original a file was exported from), held-out sets and
their reference outputs (``eval_cache``), per-output metrics in each output's own units, the thresholds and the
engines' known limits (``thresholds.toml``, ``known_limits.toml``), the accuracy check of validate and of the bench
rows, labelled-photo scores, the mutation self-check and the int8 sensitivity tools.

May import: the top-level utilities, ``backends``, ``workers``. Never timing, history or reports."""
