#!/usr/bin/env bash
# Rebuilds README.md from its parts in docs/ (kept separate so each part stays reviewable).
set -euo pipefail
cd "$(dirname "$0")/.."
python3 - <<'PY'
from pathlib import Path

def demote(text: str) -> str:
    out, fence = [], False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            fence = not fence
        elif not fence and line.startswith("#"):
            line = "#" + line
        out.append(line)
    return "\n".join(out) + "\n"

parts = [Path("docs/README_top.md"), Path("docs/README_robots.md"), Path("docs/README_status.md")]
doc = "\n".join(p.read_text() for p in parts) + "\n## Reference\n\n"
for name in ["localize", "grid", "tdma_clock", "world", "sim", "lds", "pozyx_opencr",
             "wire_mesh", "team", "hil", "eval", "drift", "fastcore"]:
    p = Path("docs/pending") / f"{name}.md"
    if p.exists():
        doc += demote(p.read_text()) + "\n"
Path("README.md").write_text(doc)
PY
