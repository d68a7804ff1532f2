"""The README's screenshot of a report's first screen: headless Chromium at 1280 x 900, as a reader opens it.

    python research/first_screen_shot.py reports/<run-id> [--out docs/images/report-first-screen.png]

The same browser flags as the suite's browser test (tests/test_report.py); the PNG is quantized to 64 colours
so the tracked file stays small.
"""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--out", type=Path, default=Path("docs/images/report-first-screen.png"))
    a = ap.parse_args()
    page = a.run_dir / "report.html"
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if not page.is_file() or exe is None:
        print(f"error: {'no ' + str(page) if not page.is_file() else 'no chromium on PATH'}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        shot = Path(tmp) / "shot.png"
        subprocess.run([exe, *FLAGS, f"--user-data-dir={tmp}/profile", f"--screenshot={shot}",
                        "--window-size=1280,900", "--hide-scrollbars", page.resolve().as_uri()],
                       capture_output=True, text=True, timeout=120)
        from PIL import Image
        Image.open(shot).convert("RGB").quantize(64).save(a.out, optimize=True)
    print(f"{a.out}: {a.out.stat().st_size:,} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
