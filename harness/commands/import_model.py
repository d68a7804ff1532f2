"""``blendbench import FILE --task T --name NAME --into DIR``: list any ONNX/TFLite file of a task in DIR."""
from __future__ import annotations

import argparse
import json


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "import",
        help="Import an ONNX/TFLite file of a task (checked against its contract) into an artifact folder.",
        description="Check FILE's inputs and outputs against the task's contract (blendshapes: landmarks "
                    "[1,146,2] px -> blendshapes [1,52] (+ rotation6d [1,6]); landmarks: image [1,256,256,3] in "
                    "[0,1] -> landmarks [1,478,3]) by shape: equal apart from size-1 dimensions, an image input "
                    "in NCHW is transposed, and MediaPipe's known layouts are adapted (its landmark model: "
                    "outputs (1,1,1,1434) + a face flag; its blendshape model: 52 scores, no rotation); any "
                    "other shape is refused (exit 2, naming the expected and found shapes). "
                    "Without --reference the file has no parity reference: its rows carry the task metrics "
                    "(MNE on the held-out sets) and say 'none (no reference given)'. "
                    "Copies FILE to DIR/imported/, records format, detected precision, sha256, the adapter, "
                    "which outputs can be compared and the reference in DIR/manifest.json (other entries are "
                    "kept). validate, bench, report and nightly then treat it like an exported variant.")
    p.add_argument("file", help="the .onnx or .tflite file")
    p.add_argument("--task", required=True, choices=["blendshapes", "landmarks"], help="the task it performs")
    p.add_argument("--name", required=True, help="variant name in rows and reports, e.g. candidate-1.5.tflite.fp16")
    p.add_argument("--into", required=True, metavar="DIR", help="artifact folder (created; manifest.json updated)")
    p.add_argument("--reference", metavar="REF",
                   help="what it is compared with (default: nothing: task metrics only, no parity check): "
                        "the file's float original (a .pt checkpoint of the task's architecture, or an "
                        ".onnx/.tflite file, run on its format's primary runtime), 'self' (the file on its primary "
                        "runtime: checks the other runtimes only) or 'task' (blendbench's own torch fp32 of the "
                        "task, shipped weights)")
    p.add_argument("--release", help="label grouping rows in budget and ratio tables (default: imported)")
    p.add_argument("--precision", help="override the detected precision (fp32, fp16, int8-dynamic, int8-static)")
    p.add_argument("--input-range", default="0,1", metavar="LO,HI",
                   help="value range the file's image input expects (default 0,1; e.g. -1,1); landmarks task only")
    p.add_argument("--licence", help="licence of the file, recorded in the manifest")
    p.add_argument("--json", action="store_true", help="print the manifest entry as JSON")


def run(args: argparse.Namespace) -> int:
    from models.errors import BadInput
    from harness.imports.importer import import_file

    try:
        lo, hi = (float(x) for x in args.input_range.split(","))
    except ValueError:
        raise BadInput(f"--input-range {args.input_range!r}: expected LO,HI like 0,1 or -1,1") from None
    if args.task != "landmarks" and (lo, hi) != (0.0, 1.0):
        raise BadInput("--input-range applies to the landmarks task's image input only")
    e = import_file(args.file, args.task, args.name, args.into, reference=args.reference, release=args.release,
                    input_range=(lo, hi), precision=args.precision, licence=args.licence)
    if args.json:
        print(json.dumps(e, indent=2))
        return 0
    a = e["adapter"]
    print(f"{e['name']}: {e['format']} {e['precision']} (detected {e['detected_precision']}), {e['bytes']:,} bytes, "
          f"sha256 {e['sha256'][:12]}…")
    print(f"  task {e['task']}; adapter {a['name']}; compared outputs: {', '.join(e['compare_outputs'])}"
          + (f"; not in the file: {', '.join(a['missing'])}" if a["missing"] else "")
          + (f"; ignored file outputs: {', '.join(d['file'] + ' (' + d['why'] + ')' for d in a['dropped'])}"
             if a["dropped"] else ""))
    print(f"  reference: {e['reference']['name']}")
    for note in e.get("notes") or []:
        print(f"  note: {note}")
    print(f"  -> {args.into}/manifest.json")
    return 0
