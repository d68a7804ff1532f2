"""Exit codes of the gate commands (validate, bench, nightly), the same in --help and the README.

0 clean; 1 a regression against the stored history, or a shipped file SLOWER than its counterpart in the
baseline release (nightly, ``blendbench release ab``: docs/regression.md, "Release A/B"); 2 bad input
(``models.errors.BadInput``: a missing or corrupt file, an unknown key); 3 a gate failure: a variant failed validation or a bench row
failed (wrong numbers, a crash, a primary runtime that cannot run the file). With both a gate failure and
a regression, 3.
"""
CLEAN, REGRESSION, BAD_INPUT, GATE_FAILURE = 0, 1, 2, 3
HELP = ("Exit codes: 0 clean; 1 regression vs the history or SLOWER than the baseline release (nightly); "
        "2 bad input; 3 gate failure (a variant failed validation or a row failed).")
