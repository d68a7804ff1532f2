"""The nightly's time budget: what runs every night, what rotates, and the rule that picks tonight's rotating work.

A full nightly has a budget (``blendbench nightly --budget 10m``). Work that costs minutes and tells little
night to night (the video step, per-op profiles, instruction counts, another device's rows) is a *rotating*
item: it registers here with how often it must run at least and what it costs::

    from harness.timing.rotation import register_rotating
    register_rotating("instruction-counts", every=4, cost_s=60.0, what="valgrind instruction counts per variant")

and the nightly asks the plan whether it runs tonight (``plan.runs(name)``) or why not
(``plan.skip_reason(name)``, the StepLog's ``skip_reason``). The rule (chosen before any night was planned
with it, and the same on every machine):

1. an item's *age* is the number of stored full nightlies since it last ran (never ran: the stored full
   nightlies + 1); its *priority* is age / every;
2. an item with priority >= 1 is due and runs whatever it costs (every item runs at least once in
   ``every`` nights);
3. the others run in order of priority (then cheaper first) while the night's estimate, the fixed work
   plus the chosen items, stays within the budget;
4. without a budget (``--budget 0``) every item runs; a quick run runs only the items registered with
   ``quick=True`` (a smoke run of what ships, never a rotation).

Estimates are measured ones: an item's cost is its seconds on the last night it ran, else its registered
``cost_s``; the fixed work is the last full nightly's seconds without the rotating items (else
``FIRST_NIGHT_S``, a fresh machine's first night: exports, held-out renders, reference outputs). Each night's
plan is recorded in its report (``report.json`` "plan") and so in the history (every stored run points at its
report): the next night reads it back (:func:`past_plans`). Pure but for :func:`past_plans`.
"""
from __future__ import annotations

import dataclasses
import json
import re
from collections import Counter
from pathlib import Path

DEFAULT_BUDGET_S = 600.0      # the full nightly on 2 cores, steady state
FIRST_NIGHT_S = 480.0         # fixed work's estimate when no full nightly is stored yet
HISTORY_NIGHTS = 30           # stored full nightlies read back for the schedule


@dataclasses.dataclass(frozen=True)
class Rotating:
    """One rotating item: runs at least once in ``every`` full nightlies; ``cost_s`` until one is measured."""
    name: str
    every: int
    cost_s: float
    what: str
    quick: bool = False


_ITEMS: dict[str, Rotating] = {}


def register_rotating(name: str, *, every: int, cost_s: float, what: str, quick: bool = False) -> Rotating:
    """Add (or replace) a rotating item; returns it. ``every`` >= 1 nights, ``cost_s`` >= 0."""
    if int(every) < 1 or float(cost_s) < 0:
        raise ValueError(f"rotating item {name!r}: every must be >= 1 and cost_s >= 0 (got {every}, {cost_s})")
    item = Rotating(name, int(every), float(cost_s), what, quick)
    _ITEMS[name] = item
    return item


def registered() -> list[Rotating]:
    return list(_ITEMS.values())


# The nightly's own rotating items (others register theirs from their own modules, imported by the nightly).
register_rotating("video", every=3, cost_s=160.0,
         what="the video step: jitter, lag and accuracy of every video pipeline, calibration, blink table")
register_rotating("op-profiles", every=7, cost_s=90.0,
         what="per-op profiles of each variant x backend (kept 7 days beside the manifest)")


def parse_budget(text: str | float | None) -> float:
    """``10m``, ``90s``, ``1h``, ``600`` -> seconds; ``0`` / ``none`` / ``off``: no budget (0.0)."""
    if text is None:
        return DEFAULT_BUDGET_S
    if isinstance(text, (int, float)):
        return max(0.0, float(text))
    s = str(text).strip().lower()
    if s in ("0", "none", "off", "no"):
        return 0.0
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*(s|sec|m|min|h)?", s)
    if not m:
        from models.errors import BadInput
        raise BadInput(f"--budget {text}: expected a duration such as 10m, 90s or 1h (0: no budget)")
    scale = {"s": 1, "sec": 1, None: 1, "m": 60, "min": 60, "h": 3600}[m.group(2)]
    return float(m.group(1)) * scale


@dataclasses.dataclass
class Plan:
    """Tonight's decision per item: ``{name: {"runs", "why", "last_ran", "age", "every", "estimate_s"}}``."""
    mode: str
    budget_s: float
    fixed_s: float
    items: dict
    first_night: bool = False
    always: list = dataclasses.field(default_factory=list)   # work that runs every night, with a note
    once: list = dataclasses.field(default_factory=list)     # what tonight built that later nights reuse

    def runs(self, name: str) -> bool:
        """Whether ``name`` runs tonight (an item nobody registered always runs)."""
        return self.items.get(name, {}).get("runs", True)

    def skip_reason(self, name: str) -> str | None:
        """None when it runs; else the StepLog's skip reason: rotated, and when it last ran."""
        it = self.items.get(name)
        if it is None or it["runs"]:
            return None
        return f"{it['why']}; last ran {it['last_ran'] or 'never'}"

    def note(self, name: str, seconds: float | None = None, ran: bool | None = None) -> None:
        """Record what an item really took tonight (its next estimate) or that it did not run after all."""
        it = self.items.get(name)
        if it is not None:
            if seconds is not None:
                it["seconds"] = round(float(seconds), 1)
            if ran is not None:
                it["runs"] = ran

    def settle(self, records: list[dict], rows: list[dict]) -> None:
        """After the steps: what the video step and the per-op profiles really took tonight (the next night's
        estimates; rows carry ``op_profile_s``), and the gate's own per-row rotation of full-set checks as a
        line that runs every night."""
        from harness.gate.row_checks import FULL_CHECK_EVERY
        video = next((r for r in records if r["name"] == "video"), None)
        if video is not None:
            ran = video["status"] != "skipped"
            self.note("video", seconds=video["seconds"] if ran else None, ran=ran)
        prof = [r["op_profile_s"] for r in rows if r.get("op_profile_s") is not None]
        self.note("op-profiles", seconds=sum(prof) if prof else None, ran=True if prof else None)
        full = sum(r.get("accuracy_check") == "full" for r in rows)
        def where(r: dict) -> str:
            return f"{r.get('backend')} at {r.get('threads')} thread(s)"
        rotated = Counter(where(r) for r in rows if r.get("rotated"))
        ran = Counter(where(r) for r in rows if where(r) in rotated and not r.get("rotated"))
        self.always = [{"name": "full-set accuracy checks",
                        "why": f"{full} row(s) tonight: each row checks its whole sets once in {FULL_CHECK_EVERY} "
                               "nights, the others a subset (harness.gate.row_checks)"}]
        if rotated:
            self.always.append({"name": "rotating rows",
                                "why": "; ".join(f"{b}: {ran[b]} file(s) tonight, {n} rotated out" for b, n in
                                                 sorted(rotated.items())) +
                                       " (each file once in its backend's cycle; harness.timing.rotating_rows)"})

    def estimate_s(self) -> float:
        return self.fixed_s + sum(it["estimate_s"] for it in self.items.values() if it["runs"])

    def record(self) -> dict:
        return {"mode": self.mode, "budget_s": self.budget_s, "fixed_s": round(self.fixed_s, 1),
                "estimate_s": round(self.estimate_s(), 1), "first_night": self.first_night,
                "rule": "harness.timing.rotation", "items": self.items, "always": self.always,
                "once": self.once}


def _last(past: list[dict], name: str) -> tuple[int | None, dict | None]:
    """(nights ago it last ran, 1 = the last stored night; that night's record) in ``past`` (newest first)."""
    for i, night in enumerate(past):
        it = (night.get("plan") or {}).get("items", {}).get(name)
        if it and it.get("runs"):
            return i + 1, {**it, "run_id": night.get("run_id"), "created": night.get("created")}
    return None, None


def fixed_estimate(past: list[dict]) -> float:
    """The last full night's seconds less its rotating items' seconds (FIRST_NIGHT_S with no stored night)."""
    for night in past:
        total = night.get("seconds")
        if total:
            items = (night.get("plan") or {}).get("items", {})
            rot = sum(float(it.get("seconds") or 0.0) for it in items.values() if it.get("runs"))
            return max(0.0, float(total) - rot)
    return FIRST_NIGHT_S


def plan_night(budget_s: float, past: list[dict], mode: str = "full", items: list[Rotating] | None = None,
               fixed_s: float | None = None) -> Plan:
    """Tonight's plan by the module's rule. ``past``: the stored full nights, newest first, each
    ``{"run_id", "created", "seconds", "plan"}`` (:func:`past_plans`)."""
    items = registered() if items is None else items
    fixed = fixed_estimate(past) if fixed_s is None else fixed_s
    plan = Plan(mode, budget_s, fixed, {}, first_night=not past)
    cands = []
    for it in items:
        ago, last = _last(past, it.name)
        age = ago if ago is not None else len(past) + 1
        est = float(last["seconds"]) if last and last.get("seconds") is not None else it.cost_s
        when = f"{last['run_id']} ({last['created']})" if last else None
        plan.items[it.name] = {"runs": False, "why": "", "last_ran": when, "age": age, "every": it.every,
                               "estimate_s": round(est, 1), "what": it.what}
        cands.append((age / it.every, est, it))
    if mode == "quick":
        for _, _, it in cands:
            rec = plan.items[it.name]
            rec["runs"], rec["why"] = it.quick, "quick run: always" if it.quick else "quick run: full nightlies only"
        return plan
    spent = fixed
    for prio, est, it in sorted(cands, key=lambda c: (-c[0], c[1], c[2].name)):
        rec = plan.items[it.name]
        if budget_s <= 0:
            rec["runs"], rec["why"] = True, "no budget: everything runs"
        elif prio >= 1:
            rec["runs"], rec["why"] = True, f"due: at least once in {it.every} nights"
        elif spent + est <= budget_s:
            rec["runs"], rec["why"] = True, f"fits the budget ({spent + est:.0f} of {budget_s:.0f} s)"
        else:
            rec["why"] = (f"rotated: {spent + est:.0f} s > budget {budget_s:.0f} s; due in "
                          f"{it.every - rec['age']} night(s)")
            continue
        spent += est
    return plan


def past_plans(runs: list[dict]) -> list[dict]:
    """The stored nights (``History.runs``, newest first) with their plans and total seconds, read from each
    run's report (a run whose report is gone counts as a night whose plan is unknown: nothing ran)."""
    out = []
    for r in runs:
        rep = {}
        try:
            rep = json.loads(Path(r.get("report_path") or "").read_text())
        except (OSError, ValueError):
            pass
        secs = sum(float(s.get("seconds") or 0.0) for s in rep.get("steps", []))
        out.append({"run_id": r["run_id"], "created": r.get("created"), "seconds": secs or None,
                    "plan": rep.get("plan") or {}})
    return out
