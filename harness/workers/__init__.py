"""Engines in their own processes: the parent side (``runner``: spawn, time out, survive crashes), the worker
entry point run in any interpreter (``worker``: standard library and numpy only at import), and warm parents that
import an engine once and fork a child per job (``warm_pool``, ``worker_server``).

May import: ``backends`` (and, in the worker, ``models.atomic`` / ``models.jsonsafe``)."""
