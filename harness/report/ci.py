"""Files for a CI system from a gate result: a JUnit XML file (one ``<testcase>`` per row) and a short
Markdown summary for a CI job page (e.g. GitHub's ``$GITHUB_STEP_SUMMARY``).

Pure functions from the result dict of validate (``{"passed", "variants": [...]}``), bench (``{"rows":
[...]}``) or nightly (its run's report: ``rows``, ``steps``, ``validation``, ``comparison``) to text, and
:func:`write_ci_files`. A case agrees with the command's exit code: a failed case is a row that fails the
run (validate: a gating entry; bench: status failed; nightly: failed or lost rows, and failed steps); a
validate entry that fails without gating (a secondary runtime that cannot run the file), and skipped,
unsupported or fallback rows are ``<skipped>``. An accuracy failure's message is
``harness.gate.bounds.reason_text`` of the row's structured failures (each :func:`failure_text`), never
text parsed back.
"""
from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

from models.atomic import atomic_write
from models.errors import BadInput

from harness.gate.bounds import failure_text, reason_text

STEPS_CLASS = "nightly.steps"
VALIDATE_THREADS = 1        # validation workers run at one thread (harness.gate.accuracy.measure)
FAILING_STATUSES = ("failed", "lost")
MAX_MESSAGE = 500           # characters of a failure's message attribute (the full reason is its text)
MAX_TABLE_ROWS = 30         # failed rows in the Markdown table; the summary stays under ~40 lines
MAX_CELL = 160
_NOT_XML = re.compile("[^\t\n\r\x20-\ud7ff\ue000-\ufffd\U00010000-\U0010ffff]")


def _xml_text(s) -> str:
    """``s`` as text XML 1.0 can hold (a worker's output may carry escape codes or NULs)."""
    return _NOT_XML.sub("?", "" if s is None else str(s))


def _first_line(s: str, limit: int = MAX_MESSAGE) -> str:
    line = (s or "").strip().splitlines()[0] if (s or "").strip() else ""
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _failure(row: dict) -> tuple[str, str]:
    """(message, text) of a failed row: its structured accuracy failures rendered once, else its reason."""
    if row.get("failures"):
        return reason_text(row["failures"]), "\n".join(failure_text(f) for f in row["failures"])
    reason = row.get("reason") or f"{row.get('status') or 'failed'} (no reason given)"
    return _first_line(reason), reason


def _outcome(row: dict, validate: bool) -> tuple[str, str, str]:
    """("passed" | "failed" | "skipped", message, text) of one row."""
    if validate:
        if row.get("passed") is True:
            return "passed", "", ""
        if row.get("passed") is None:
            return "skipped", _first_line(row.get("reason") or "skipped"), ""
        if not row.get("gating", True):
            msg, _ = _failure(row)
            return "skipped", _first_line(f"not gating (secondary runtime): {msg}"), ""
        return ("failed", *_failure(row))
    status = row.get("status")
    if status == "ok":
        return "passed", "", ""
    if status in FAILING_STATUSES:
        return ("failed", *_failure(row))
    reason = row.get("reason") or ""
    if not reason.startswith(str(status)):
        reason = f"{status}: {reason}" if reason else str(status)
    return "skipped", _first_line(reason), ""


def _row_case(row: dict, validate: bool, with_device: bool) -> dict:
    variant = row.get("name" if validate else "variant") or "?"
    backend = row.get("runtime" if validate else "backend") or "?"
    threads = row.get("threads", VALIDATE_THREADS if validate else None)
    name = f"{variant} on {backend} t={threads if threads is not None else '?'}"
    if with_device and row.get("device"):
        name += f" [{row['device']}]"
    outcome, message, text = _outcome(row, validate)
    secs = next((row[k] for k in ("wall_s", "bench_s", "seconds") if isinstance(row.get(k), (int, float))), None)
    return {"classname": row.get("model") or "?", "name": name, "time": secs, "outcome": outcome,
            "message": message, "text": text, "variant": variant, "backend": backend, "threads": threads,
            "measured": _measured(row), "status": row.get("status"), "reason": row.get("reason")}


def _measured(row: dict) -> bool:
    """Whether a row was measured: ok, or failed on its accuracy bounds (the numbers were taken), as
    ``harness.gate.coverage`` counts a run's coverage."""
    return row.get("status") == "ok" or bool(row.get("failures"))


def _step_case(step: dict, validation: dict | None) -> dict:
    message = _first_line(step.get("detail") or step.get("error") or "failed")
    text = step.get("traceback") or step.get("detail") or step.get("error") or ""
    if step.get("name") == "validate" and validation:
        bad = [e for e in validation.get("variants", []) if e.get("passed") is False and e.get("gating", True)]
        text = "\n".join([text] + [f"- {e.get('name')} on {e.get('runtime')}: {_failure(e)[0]}" for e in bad])
    return {"classname": STEPS_CLASS, "name": step.get("name") or "?", "time": step.get("seconds"),
            "outcome": "failed", "message": message, "text": text, "step": True}


def is_validate_result(result: dict) -> bool:
    return "variants" in result and "rows" not in result


def ci_cases(result: dict) -> list[dict]:
    """One case per row (validate: variant x runtime; bench/nightly: variant x backend x threads), then one
    per failed nightly step: {classname, name, time, outcome, message, text, ...}."""
    validate = is_validate_result(result)
    rows = result.get("variants" if validate else "rows") or []
    with_device = len({r.get("device") for r in rows if r.get("device")}) > 1
    cases = [_row_case(r, validate, with_device) for r in rows]
    cases += [_step_case(s, result.get("validation")) for s in result.get("steps") or []
              if s.get("status") == "failed"]
    return cases


def _counts(cases: list[dict]) -> dict[str, str]:
    n = Counter(c["outcome"] for c in cases)
    times = [c["time"] for c in cases if c.get("time") is not None]
    out = {"tests": str(len(cases)), "failures": str(n["failed"]), "errors": "0", "skipped": str(n["skipped"])}
    return {**out, "time": f"{sum(times):.3f}"} if times else out      # no time known: none claimed


def junit_xml(result: dict, suite: str = "blendbench") -> str:
    """The JUnit XML document of ``result``: ``<testsuites><testsuite name=suite tests failures errors
    skipped time>`` with one ``<testcase classname name [time]>`` per case (:func:`ci_cases`)."""
    cases = ci_cases(result)
    counts = _counts(cases)
    root = ET.Element("testsuites", {"name": suite, **{k: v for k, v in counts.items() if k != "skipped"}})
    ts = ET.SubElement(root, "testsuite", {"name": suite, **counts})
    if result.get("run_id"):
        props = ET.SubElement(ts, "properties")
        ET.SubElement(props, "property", name="run_id", value=_xml_text(result["run_id"]))
    for c in cases:
        attrs = {"classname": _xml_text(c["classname"]), "name": _xml_text(c["name"])}
        if c.get("time") is not None:
            attrs["time"] = f"{float(c['time']):.3f}"
        tc = ET.SubElement(ts, "testcase", attrs)
        if c["outcome"] == "failed":
            el = ET.SubElement(tc, "failure", message=_xml_text(c["message"]),
                               type="accuracy" if c["message"].startswith("accuracy (") else "failure")
            el.text = _xml_text(c["text"])
        elif c["outcome"] == "skipped":
            ET.SubElement(tc, "skipped", message=_xml_text(c["message"]))
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _ci_coverage(result: dict, cases: list[dict]) -> dict:
    """{"measured", "planned", "missing": [{"variant", "backend", "threads", "status", "why"}]}: the result's
    own ``coverage`` when it has one, else counted from its rows the same way (planned: every row)."""
    cov = result.get("coverage")
    if isinstance(cov, dict) and isinstance(cov.get("measured"), int) and isinstance(cov.get("planned"), int):
        return {"measured": cov["measured"], "planned": cov["planned"], "missing": list(cov.get("missing") or [])}
    if result.get("rows"):          # a bench or nightly result: the gate's own coverage rule
        from harness.gate.coverage import coverage
        cov = coverage(result["rows"])
        return {"measured": cov["measured"], "planned": cov["planned"], "missing": cov["missing"]}
    rows = [c for c in cases if not c.get("step")]          # validate: one case per variant x runtime
    missing = [{"variant": c["variant"], "backend": c["backend"], "threads": c["threads"], "status": c["status"],
                "why": _first_line(c["reason"] or "", 200)} for c in rows if not c["measured"]]
    return {"measured": len(rows) - len(missing), "planned": len(rows), "missing": missing}


def _why(m) -> str:
    """Why a missing row was not measured (its reason, else its status)."""
    if isinstance(m, dict):
        return _cell(m.get("why") or m.get("reason") or m.get("status") or "no reason given")
    return _cell(m)


def verdict_line(result: dict, cases: list[dict] | None = None) -> str:
    """``FAILED: 3 of 162 rows failed; measured 120 of 162 planned rows`` (PASSED / REGRESSION)."""
    cases = ci_cases(result) if cases is None else cases
    rows = [c for c in cases if not c.get("step")]
    failed = sum(c["outcome"] == "failed" for c in rows)
    steps = [c["name"] for c in cases if c.get("step")]
    regressions = (result.get("comparison") or {}).get("regressions")
    word = "FAILED" if failed or steps else "REGRESSION" if regressions else "PASSED"
    parts = [f"{word}: {failed} of {len(rows)} rows failed"]
    if steps:
        parts.append(f"failed step{'s' * (len(steps) != 1)}: {', '.join(steps)}")
    if regressions:
        parts.append(_first_line(str(result["comparison"].get("summary") or f"{len(regressions)} regressions")))
    cov = _ci_coverage(result, cases)
    parts.append(f"measured {cov['measured']} of {cov['planned']} planned rows")
    return "; ".join(parts)


def _cell(s) -> str:
    s = _first_line(str(s if s is not None else ""), MAX_CELL)
    return s.replace("|", "\\|")


def summary_md(result: dict, title: str | None = None) -> str:
    """A short Markdown summary: the verdict line first, the counts, then a table of the failed rows
    (variant, backend, threads, reason; at most ``MAX_TABLE_ROWS``) and failed steps."""
    cases = ci_cases(result)
    rows = [c for c in cases if not c.get("step")]
    lines = [verdict_line(result, cases), ""]
    if title:
        lines += [_cell(title), ""]
    counts = Counter(c["outcome"] for c in rows)
    lines.append("rows: " + (", ".join(f"{n} {o}" for o, n in sorted(counts.items())) or "none"))
    why = Counter(_why(m) for m in _ci_coverage(result, cases)["missing"])
    if why:
        lines.append(f"not measured ({sum(why.values())}): " + "; ".join(f"{n} × {w}" for w, n in why.most_common(3))
                     + (f"; +{len(why) - 3} other reasons" if len(why) > 3 else ""))
    failed = [c for c in rows if c["outcome"] == "failed"]
    if failed:
        lines += ["", "| variant | backend | threads | reason |", "| --- | --- | --- | --- |"]
        lines += [f"| {_cell(c['variant'])} | {_cell(c['backend'])} | {_cell(c['threads'])} | {_cell(c['message'])} |"
                  for c in failed[:MAX_TABLE_ROWS]]
        if len(failed) > MAX_TABLE_ROWS:
            lines.append(f"\n… and {len(failed) - MAX_TABLE_ROWS} more failed rows (the JUnit file or the report "
                         f"lists every row)")
    for c in cases:
        if c.get("step"):
            lines.append(f"\n- step **{_cell(c['name'])}** failed: {_cell(c['message'])}")
    return "\n".join(lines) + "\n"


def check_writable(path: str | Path, flag: str) -> None:
    """BadInput (one line) unless a file can be written at ``path``: called before a long run, so a
    bad ``--junit`` / ``--summary-md`` path fails at once rather than after the run."""
    import os
    p = Path(path).expanduser().absolute()
    if p.is_dir():
        raise BadInput(f"{flag} {path}: is a folder, not a file")
    parent = p.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise BadInput(f"{flag} {path}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise BadInput(f"{flag} {path}: cannot write in {parent}")


def write_ci_files(result: dict, *, junit: str | Path | None = None, summary: str | Path | None = None,
                   suite: str = "blendbench", title: str | None = None) -> list[Path]:
    """Write the JUnit file and/or the Markdown summary of ``result`` atomically; the paths written.
    A write that fails is BadInput naming the file."""
    out = []
    for path, flag, make in ((junit, "--junit", lambda: junit_xml(result, suite)),
                             (summary, "--summary-md", lambda: summary_md(result, title))):
        if path is None:
            continue
        text = make()
        try:
            out.append(atomic_write(Path(path).expanduser(), text))
        except OSError as e:
            raise BadInput(f"{flag} {path}: cannot write: {e.strerror or e}") from None
    return out
