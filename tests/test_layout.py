"""The house rules of the tree, checked on the source (ast, nothing imported): small modules, one name per
concept, data flowing one way (models -> quantization -> harness) and no import cycles between modules."""
from __future__ import annotations

import ast
import fnmatch
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("models", "quantization", "harness")
LAYER = {"models": 0, "quantization": 1, "harness": 2}
MAX_LINES = 400

# Names defined at the top level of several modules on purpose: one concept behind one interface, each module
# one implementation of it. name -> the files (globs) that may define it.
SHARED_INTERFACES = {
    "register": ["harness/commands/*.py"],               # a CLI command: register(subparsers) ...
    "run": ["harness/commands/*.py"],                    # ... and run(args) -> int (docs/CONTRACTS.md)
    "main": ["harness/cli.py", "harness/workers/worker.py"],     # process entry points
    **{n: ["quantization/export_onnx.py", "quantization/export_tflite.py"]   # one converter per format, called
       for n in ("fp32", "fp16", "int8_dynamic", "int8_static", "int8_static_mixed", "op_counts")},   # via variants
    **{n: ["models/*/task.py"]                           # a task's contract, read through its ModelSpec
       for n in ("spec", "calibration", "make_eval_set", "score", "predict")},
    "score": ["models/*/task.py", "models/*/labelled.py"],   # (outputs, EvalSet) -> metrics, held-out or labelled
    "flops": ["models/*/network.py"],                    # a network's FLOPs per input at its own size
    "train": ["models/*/train.py"],                      # each model's training loop (blendbench train)
    "ship": ["models/*/ship.py"],                        # each model's shipping (blendbench ship)
}


def _files(*roots: str) -> list[Path]:
    return sorted(p for r in roots for p in (REPO / r).rglob("*.py") if "__pycache__" not in p.parts)


def _module_name(p: Path) -> str:
    parts = list(p.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(p: Path, known: set[str]) -> set[str]:
    """The known modules ``p`` imports at run time, at the top or inside a function (relative imports
    resolved; ``from pkg import module`` is the module, not the package; ``if TYPE_CHECKING:`` left out)."""
    mod = _module_name(p)
    pkg = mod if p.name == "__init__.py" else mod.rpartition(".")[0]
    tree = ast.parse(p.read_text())
    typing_only = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
                   and "TYPE_CHECKING" in ast.unparse(node.test) for n in ast.walk(node)}
    out = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                base = ".".join([*up, base] if base else up)
            subs = {f"{base}.{a.name}" for a in node.names} & known
            out.update(subs or {base})
    return out & known


def test_no_module_over_400_lines():
    long = {str(p.relative_to(REPO)): n for p in _files(*PACKAGES, "tests")
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"split these (> {MAX_LINES} lines): {long}"


def test_one_name_per_concept():
    where = defaultdict(set)
    for p in _files(*PACKAGES):
        for node in ast.parse(p.read_text()).body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                where[node.name].add(str(p.relative_to(REPO)))
    clashes = {}
    for name, files in where.items():
        allowed = SHARED_INTERFACES.get(name, [])
        if len(files) > 1 and not all(any(fnmatch.fnmatch(f, g) for g in allowed) for f in files):
            clashes[name] = sorted(files)
    assert not clashes, f"one name, several concepts (rename, or merge behind one interface): {clashes}"


def test_data_flows_one_way():
    files = _files(*PACKAGES)
    known = {_module_name(p) for p in files}
    upward = []
    for p in files:
        own = LAYER[p.relative_to(REPO).parts[0]]
        for m in _imports(p, known):
            top = m.split(".")[0]
            if top in LAYER and LAYER[top] > own:
                upward.append(f"{p.relative_to(REPO)} imports {m}")
    assert not upward, "models -> quantization -> harness, never back: " + "; ".join(sorted(set(upward)))


def test_no_import_cycles_between_modules():
    files = _files(*PACKAGES)
    known = {_module_name(p): p for p in files}
    graph = {m: sorted(_imports(p, set(known)) - {m}) for m, p in known.items()}
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for n in graph[m]:
            if state.get(n) == 1:
                cycles.append(path[path.index(n):] + [n])
            elif n not in state:
                visit(n, path + [n])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


# harness/ by concern: each sub-package imports only the ones before it (top-level utilities first, the CLI last)
HARNESS_LAYERS = [
    {"cells", "exitcodes", "machine", "progress", "runtimes", "stages", "toml_files"},
    {"backends"}, {"workers"}, {"gate"}, {"timing"}, {"history"}, {"imports"}, {"release"}, {"upgrades"}, {"report"},
    {"pipeline"}, {"video"}, {"cluster"}, {"compare", "nightly"}, {"commands", "cli"},
]
MAX_HARNESS_TOP_MODULES = 12
MAX_FUNCTION_LINES = 80


def _harness_unit(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "harness" and len(parts) > 1 else None


def test_harness_is_grouped_by_concern():
    top = sorted(p.name for p in (REPO / "harness").glob("*.py") if p.name != "__init__.py")
    assert len(top) <= MAX_HARNESS_TOP_MODULES, f"{len(top)} modules directly in harness/ (move some): {top}"
    units = {u for layer in HARNESS_LAYERS for u in layer}
    here = {p.stem for p in (REPO / "harness").glob("*.py") if p.name != "__init__.py"} | \
        {p.name for p in (REPO / "harness").iterdir() if (p / "__init__.py").is_file()}
    assert here <= units, f"place these in HARNESS_LAYERS: {sorted(here - units)}"
    for p in (REPO / "harness").iterdir():
        if (p / "__init__.py").is_file():
            assert ast.get_docstring(ast.parse((p / "__init__.py").read_text())), \
                f"harness/{p.name}/__init__.py must say what it owns and what it may import"


def test_harness_sub_packages_import_one_way():
    rank = {u: i for i, layer in enumerate(HARNESS_LAYERS) for u in layer}
    files = _files("harness")
    known = {_module_name(p) for p in files}
    upward = []
    for p in files:
        src = _harness_unit(_module_name(p))
        for m in _imports(p, known):
            dst = _harness_unit(m)
            if src in rank and dst in rank and src != dst and rank[dst] > rank[src]:
                upward.append(f"{p.relative_to(REPO)} imports {m}")
    assert not upward, "harness sub-packages import only the ones before them: " + "; ".join(sorted(set(upward)))


def test_no_function_over_80_lines_in_harness():
    long = [f"{p.relative_to(REPO)}:{n.lineno} {n.name} ({n.end_lineno - n.lineno + 1} lines)"
            for p in _files("harness") for n in ast.walk(ast.parse(p.read_text()))
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > MAX_FUNCTION_LINES]
    assert not long, f"split these (> {MAX_FUNCTION_LINES} lines): {long}"


def _tracked_text_files() -> list[Path]:
    import subprocess
    try:
        names = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
        paths = [REPO / n for n in names.decode().split("\0") if n]
    except (OSError, subprocess.CalledProcessError):      # not a git checkout: every file of the tree
        paths = [p for p in REPO.rglob("*") if p.is_file() and ".git" not in p.parts]
    return [p for p in paths if p.is_file() and p.suffix in {".py", ".md", ".toml", ".txt", ".json", ".sh", ".cfg",
                                                              ".yaml", ".yml", ".html", ""}]


def test_no_text_names_a_work_session_or_an_issue_number():
    import re
    word = re.compile(r"\b(session[ -]\d|issue \d)", re.IGNORECASE)
    hits = []
    for p in _tracked_text_files():
        try:
            text = p.read_text()
        except (UnicodeDecodeError, OSError):
            continue
        hits += [f"{p.relative_to(REPO)}:{i}: {line.strip()[:100]}" for i, line in enumerate(text.splitlines(), 1)
                 if word.search(line)]
    assert not hits, "say what a thing is, not which work session or issue made it:\n" + "\n".join(hits[:40])


def test_scripts_holds_only_set_up_and_run_outputs_are_not_tracked():
    assert sorted(p.name for p in (REPO / "scripts").iterdir()) == ["install.sh", "pg_test_server.sh"]
    tracked = [p for p in _tracked_text_files() if "reports" in p.relative_to(REPO).parts[:1]]
    assert len(tracked) <= 20, f"{len(tracked)} tracked files under reports/: generated outputs are not tracked"
