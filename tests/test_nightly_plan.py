"""The nightly's time budget (harness/timing/rotation.py): the rotation rule, the plan's record, --budget."""
from __future__ import annotations

import json

import pytest

from harness.timing.rotation import Rotating, parse_budget, past_plans, plan_night
from models.errors import BadInput

ITEMS = [Rotating("video", every=3, cost_s=160.0, what="v"), Rotating("op-profiles", every=7, cost_s=90.0, what="p"),
         Rotating("icount", every=2, cost_s=60.0, what="i")]


def _night(i: int, ran: dict[str, float], total: float = 500.0) -> dict:
    return {"run_id": f"r{i}", "created": f"2026-12-{i:02d}", "seconds": total,
            "plan": {"items": {n: {"runs": True, "seconds": s} for n, s in ran.items()}}}


def test_budget_durations_and_bad_input():
    assert parse_budget("10m") == 600 and parse_budget("90s") == 90 and parse_budget("1h") == 3600
    assert parse_budget("600") == 600 and parse_budget("0") == 0 and parse_budget(None) == 600
    with pytest.raises(BadInput, match="--budget ten"):
        parse_budget("ten")


def test_first_night_fills_the_budget_cheapest_first_and_says_it_is_a_first_night():
    plan = plan_night(600.0, [], items=ITEMS, fixed_s=400.0)
    assert plan.first_night
    runs = {n for n, it in plan.items.items() if it["runs"]}
    # priorities: icount 1/2, video 1/3, op-profiles 1/7; 400 + 60 + 160 > 600: video rotates, 400 + 60 + 90 fits
    assert runs == {"icount", "op-profiles"}, plan.items
    assert plan.skip_reason("video").startswith("rotated: 620 s > budget 600 s; due in 2 night(s)")
    assert plan.skip_reason("video").endswith("last ran never") and plan.skip_reason("icount") is None
    assert plan.runs("not-registered")


def test_an_item_runs_at_least_once_in_its_every_nights_whatever_the_budget():
    past: list[dict] = []
    ran_on = {it.name: [] for it in ITEMS}
    for night in range(14):
        plan = plan_night(10.0, past, items=ITEMS, fixed_s=400.0)      # a budget nothing fits in
        for n, it in plan.items.items():
            if it["runs"]:
                ran_on[n].append(night)
        past.insert(0, {"run_id": f"n{night}", "created": str(night), "seconds": 500.0, "plan": plan.record()})
    for it in ITEMS:
        gaps = [b - a for a, b in zip([-1] + ran_on[it.name], ran_on[it.name])]
        assert ran_on[it.name] and max(gaps) <= it.every, (it.name, ran_on[it.name])
    assert plan_night(10.0, past, items=ITEMS, fixed_s=400.0).items["video"]["last_ran"].startswith("n1")


def test_measured_costs_and_fixed_work_come_from_the_last_nights():
    past = [_night(2, {"icount": 20.0}, total=420.0), _night(1, {"video": 100.0}, total=600.0)]
    plan = plan_night(600.0, past, items=ITEMS)
    assert plan.fixed_s == 400.0                          # the last night's 420 s less its 20 s icount
    assert plan.items["video"]["estimate_s"] == 100.0 and plan.items["icount"]["estimate_s"] == 20.0
    assert plan.items["video"]["age"] == 2 and plan.items["op-profiles"]["age"] == 3


def test_no_budget_runs_everything_and_quick_runs_only_quick_items():
    assert all(it["runs"] for it in plan_night(0.0, [], items=ITEMS).items.values())
    quick = plan_night(600.0, [], mode="quick", items=ITEMS + [Rotating("smoke", 1, 1.0, "s", quick=True)])
    assert {n for n, it in quick.items.items() if it["runs"]} == {"smoke"}
    assert quick.skip_reason("video").startswith("quick run: full nightlies only")


def test_plan_is_read_back_from_the_stored_reports(tmp_path):
    rep = tmp_path / "report.json"
    rep.write_text(json.dumps({"steps": [{"seconds": 100.0}, {"seconds": 50.5}],
                               "plan": {"items": {"video": {"runs": True, "seconds": 40.0}}}}))
    got = past_plans([{"run_id": "a", "created": "t", "report_path": str(rep)},
                      {"run_id": "b", "created": "t0", "report_path": str(tmp_path / "gone.json")}])
    assert got[0]["seconds"] == 150.5 and got[0]["plan"]["items"]["video"]["seconds"] == 40.0
    assert got[1] == {"run_id": "b", "created": "t0", "seconds": None, "plan": {}}


def test_settle_records_tonights_seconds_and_the_gate_rotation():
    plan = plan_night(0.0, [], items=ITEMS)
    plan.settle([{"name": "video", "status": "ok", "seconds": 12.3}],
                [{"op_profile_s": 1.5, "accuracy_check": "full"}, {"op_profile_s": 0.5, "accuracy_check": "subset"}])
    rec = plan.record()
    assert rec["items"]["video"]["seconds"] == 12.3 and rec["items"]["op-profiles"]["seconds"] == 2.0
    assert rec["always"][0]["why"].startswith("1 row(s) tonight")
    plan.settle([{"name": "video", "status": "skipped", "seconds": 0.0}], [])
    assert not plan.runs("video")
