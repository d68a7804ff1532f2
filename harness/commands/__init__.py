"""The CLI's commands, one module each: ``register(subparsers)`` adds its parser (with help) and ``run(args)
-> int`` does it (``harness.cli`` imports a command's module only when that command runs). Commands are thin:
they parse, call the library (gate, timing, history, report, video, ...) and print.

May import: everything in harness/."""
