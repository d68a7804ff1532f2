"""The options every command spells the same way: ``--backends a,b``, ``--threads 1,2``, ``--models a,b``,
``--config TOML``; the gate commands' CI files ``--junit FILE`` / ``--summary-md FILE``. Lists are
comma-separated; commands without a positional argument (nightly) also take them space-separated as they
used to (``--backends litert torch``)."""
from __future__ import annotations

import argparse

from models.errors import BadInput


class ListArg(argparse.Action):
    """Comma- and/or space-separated values into one list (``int`` items with ``type_=int``)."""

    def __init__(self, *a, type_=str, nargs=None, **kw):
        self.type_ = type_
        super().__init__(*a, nargs=nargs, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        values = values if isinstance(values, list) else [values]
        items = [x.strip() for v in values for x in str(v).split(",") if x.strip()]
        try:
            out = [self.type_(x) for x in items]
        except ValueError:
            raise BadInput(f"{option_string} {','.join(items)}: expected comma-separated "
                           f"{'integers like 1,2' if self.type_ is int else 'names'}") from None
        if self.type_ is int and any(t < 1 for t in out):
            raise BadInput(f"{option_string} {','.join(items)}: thread counts must be positive integers")
        setattr(namespace, self.dest, out or None)


def add_list_options(p: argparse.ArgumentParser, *, backends: bool = True, threads: bool = True,
                     models: bool = True, config: bool = True, threads_default=None, spaces: bool = False,
                     backends_help: str = "comma-separated backends (default: all)", threads_help: str | None = None,
                     config_help: str = "thresholds TOML overriding harness/gate/thresholds.toml key by key") -> None:
    nargs = "+" if spaces else None
    if backends:
        p.add_argument("--backends", "--backend", dest="backends", action=ListArg, nargs=nargs, metavar="A,B",
                       help=backends_help)
    if threads:
        p.add_argument("--threads", action=ListArg, nargs=nargs, type_=int, metavar="1,2", default=threads_default,
                       help=threads_help or
                       f"comma-separated thread counts (default: {','.join(map(str, threads_default or [1, 2]))})")
    if models:
        p.add_argument("--models", action=ListArg, nargs=nargs, metavar="A,B",
                       help="only the variants of these models (names or globs, comma-separated)")
    if config:
        p.add_argument("--config", metavar="TOML", help=config_help)


def add_labelled_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--eval-images", metavar="DIR",
                   help="labelled face images for the landmark task (each with <stem>.pts, iBUG 68 points, or "
                        "<stem>.json, 478 points): NME per variant beside the synthetic MNE")
    p.add_argument("--eval-data", metavar="F.npz",
                   help="labelled data for the blendshape task (landmarks146 (N,146,2) + coeffs (N,52)): score "
                        "MAE per variant")


class OutFileArg(argparse.Action):
    """A file the command writes at the end, checked when parsed (its folder exists or can be made and is
    writable), so a bad path is one clear line before a long run rather than after it."""

    def __call__(self, parser, namespace, values, option_string=None):
        from harness.report.ci import check_writable
        check_writable(values, option_string)
        setattr(namespace, self.dest, values)


def add_ci_options(p: argparse.ArgumentParser) -> None:
    """``--junit FILE`` and ``--summary-md FILE`` (``harness.report.ci``), written when the command ends."""
    g = p.add_argument_group("CI files")
    g.add_argument("--junit", action=OutFileArg, metavar="FILE",
                   help="also write a JUnit XML file: one testcase per row (variant on backend t=threads), a "
                        "failed row as <failure> with its reason, a skipped or unsupported one as <skipped>")
    g.add_argument("--summary-md", "--ci-summary", dest="summary_md", action=OutFileArg, metavar="FILE",
                   help="also write a short Markdown summary (verdict with counts, then the failed rows) for "
                        "a CI job page, e.g. --summary-md \"$GITHUB_STEP_SUMMARY\" (the file is replaced)")
