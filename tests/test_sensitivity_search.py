"""`blendbench sensitivity --search` on the tiny blendshape model: the smallest set of layers kept float that meets
bounds the fully quantized file misses, greedy and by bisection, each step's cost, the recipe written as TOML."""
from __future__ import annotations

import json
import tomllib

import pytest

from harness.cli import main
from harness.commands.sensitivity import search_table
from harness.gate.sensitivity import search
from quantization import float_layers

MODEL = "blendshapes-tiny"
# the tiny model's fully quantized int8-static file reads coef_p99 ~0.003 on 8 + 8 samples (its random weights
# make small coefficients); a bound under that makes the search keep layers float, one looser than the fp32 file
# (0) leaves it something to find
STRICT = "[int8-static]\ncoef_p99 = 0.0025\nrot_p99_deg = 10.0\n"


@pytest.fixture(scope="module")
def bounds(tmp_path_factory):
    p = tmp_path_factory.mktemp("bounds") / "strict.toml"
    p.write_text(STRICT)
    return p


@pytest.fixture(scope="module")
def result(bounds):
    return search(MODEL, "int8-static", "both", n=8, calib_n=16, config=bounds, timing_s=0.01)


def test_the_search_starts_fully_quantized_and_ends_on_the_first_passing_set(result):
    steps = {s: [x for x in result["steps"] if x["strategy"] == s] for s in ("bisect", "greedy")}
    for s, rows in steps.items():
        assert rows[0]["change"] == "(fully quantized)" and rows[0]["n_float"] == 0 and not rows[0]["passed"]
        assert result["results"][s]["passed"] and result["results"][s]["n_float"] >= 1
        assert all(0 < r["bytes"] and r["worst"]["metric"] in result["bounds"] for r in rows)
        assert all(r["latency_ratio"] > 0 for r in rows)                  # each step timed against step 0
    greedy = steps["greedy"]
    assert [r["passed"] for r in greedy] == [False] * (len(greedy) - 1) + [True]     # stops at the first pass
    assert [r["n_float"] for r in greedy] == list(range(len(greedy)))              # one layer more per step
    k = result["results"]["bisect"]["n_float"]
    below = [r for r in steps["bisect"] if r["n_float"] == k - 1]
    assert k == 1 or (below and not below[0]["passed"])           # bisection: one layer fewer fails
    r = result["recipe"]
    assert r["n_float"] == min(result["results"][s]["n_float"] for s in steps) and r["worst"]["passed"]
    assert float_layers.float_first(MODEL, "int8-static") == 0      # the override ended with the search


def test_the_table_says_what_each_step_costs(result):
    table = search_table(result)
    assert "| strategy | step | layers float | change | bytes (% of fp32) | latency vs fully quantized |" in table
    assert "a short timing, not a bench row" in table and "ONNX Runtime CPU, 1 thread" in table
    assert "| greedy | 1 | 1 | + /" in table and "coef_p99 " in table and "/ 0.0025" in table
    assert table.splitlines()[-1].startswith(f"recipe ({result['recipe']['found_by']}): ")


def test_cli_writes_the_recipe_as_a_float_layers_row(bounds, tmp_path, capsys):
    recipe = tmp_path / "float_layers.toml"
    recipe.write_text("[other]\nint8-static = 3\n")
    rc = main(["sensitivity", MODEL, "--search", "bisect", "--direction", "reverse", "--n", "8", "--calib-n", "16",
               "--config", str(bounds), "--timing-s", "0", "--write-recipe", str(recipe),
               "--json", str(tmp_path / "s.json")])
    out = capsys.readouterr().out
    assert rc == 0 and "not timed (--timing-s 0)" in out and "| bisect | 0 | 0 | (fully quantized) |" in out
    doc = json.loads((tmp_path / "s.json").read_text())
    layers = doc["recipe"]["layers"]
    assert doc["direction"] == "reverse" and layers and "greedy" not in doc["results"]
    stored = tomllib.loads(recipe.read_text())
    assert stored["other"] == {"int8-static": 3}                                   # the rest of the file kept
    value = stored[MODEL]["int8-static-mixed"]           # int8-static stays the fully quantized file
    assert value == (doc["recipe"]["first_n"] if doc["recipe"]["first_n"] is not None else layers)
    assert "--search`: " in recipe.read_text() and f"wrote {recipe}" in out


def test_search_bad_input_is_one_line(capsys):
    for argv, msg in ((["--search", "--mode", "quant-one"], "--mode quant-one does not apply"),
                      (["--write-recipe", "x.toml"], "--write-recipe needs --search"),
                      (["--search", "--layers", "/nope"], "no such node /nope"),
                      (["--search", "--timing-s", "-1"], "--timing-s -1")):
        assert main(["sensitivity", MODEL, "--n", "4", "--calib-n", "8", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and msg in err[0], err


def test_tflite_check_bisects_upward_when_the_tflite_file_needs_more(result, monkeypatch, tmp_path):
    """The TFLite file checked at the search's first-N answer; here (a stand-in exporter and gate) it needs 4."""
    import copy

    import harness.gate.validate as validate
    import quantization.export as export
    from harness.gate.sensitivity import tflite_check
    built = []

    def fake_export(out, models, **kw):
        assert kw["variants"] == "tflite.fp32,tflite.int8-static"
        built.append(float_layers.float_first(MODEL, "int8-static"))
        return {}

    def fake_validate(d, **kw):
        assert kw["backends"] == ["litert"]
        k = built[-1]
        worst = {"metric": "coef_p99", "value": 0.001 * (6 - k), "threshold": 0.0025, "passed": k >= 4}
        return {"variants": [{"precision": "fp32", "bytes": 1000, "passed": True, "limiting": None},
                             {"precision": "int8-static", "bytes": 500 + k, "passed": k >= 4, "limiting": worst}]}
    monkeypatch.setattr(export, "export_all", fake_export)
    monkeypatch.setattr(validate, "validate_dir", fake_validate)
    res = tflite_check(copy.deepcopy(result), MODEL, tmp_path)
    start = result["recipe"]["first_n"]
    assert built[0] == start and built[1] == len(result["convs"]) and 4 in built and 3 in built
    assert res["tflite"] == {"first_n": 4, "checked_from": start}
    assert res["recipe"]["first_n"] == 4 and res["recipe"]["found_by"] == "bisect + tflite"
    assert res["recipe"]["layers"] == result["convs"][:4] and res["recipe"]["bytes_pct"] == 50.4
    assert [s["strategy"] for s in res["steps"][-len(built):]] == ["tflite"] * len(built)
    assert float_layers.float_first(MODEL, "int8-static") == 0


def test_cli_tflite_check_exports_and_validates_the_tflite_file(tmp_path, capsys):
    from pathlib import Path
    bounds = Path(__file__).with_name("tiny_thresholds.toml")        # loose enough: nothing needs to stay float
    rc = main(["sensitivity", MODEL, "--search", "bisect", "--tflite", "--n", "8", "--calib-n", "16",
               "--config", str(bounds), "--timing-s", "0", "--json", str(tmp_path / "s.json")])
    out = capsys.readouterr().out
    doc = json.loads((tmp_path / "s.json").read_text())
    assert rc == 0 and "| tflite | 0 | 0 | first 0 (LiteRT) |" in out and 'Rows "tflite"' in out
    assert doc["tflite"] == {"first_n": 0, "checked_from": 0} and doc["recipe"]["first_n"] == 0
