"""Video mode: the tracking loop over frames (``loop``), ``blendbench run VIDEO`` (``run``), temporal filters
and the neutral calibration (``filters``), and the measurements of jitter, lag and accuracy on synthetic sequences
(``temporal``, ``bench``).

May import: the top-level utilities, ``pipeline`` and what it imports."""
