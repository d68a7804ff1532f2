"""Runtime upgrades, A/B: the release before a pinned runtime (its side venv, ``harness.runtimes.SIDE_ENVS``;
its backend ``harness.backends.*_previous``) against the pinned one, on every variant of one artifact folder, in
one interleaved run (``blendbench compare --runtime onnxruntime==1.31.1 DIR``).

Owns the A/B driver and its table. May import the sub-packages before it in the layout (backends, workers, gate,
timing, history, imports); nothing below ``harness.commands`` imports it but its command.
"""
