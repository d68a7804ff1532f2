"""Files from elsewhere: ``blendbench import`` of any ONNX / TFLite file of a task (``importer``), MediaPipe's
released models as baseline rows (``baselines``), and latency ratios with intervals (``ratios``).

May import: the top-level utilities, ``backends``, ``gate``, ``timing``, ``history``."""
