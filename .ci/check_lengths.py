"""Every Python file stays under 600 lines once ``ruff format`` has run (the project's limit).

Formats a scratch copy of the tracked tree (the working tree is not touched) and lists each
``.py`` file of 600 lines or more, before and after formatting; exit status 1 if any.
Run from anywhere: ``python .ci/check_lengths.py`` (needs ruff, as `.ci/run` installs it).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

LIMIT = 600
ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard", "*.py", "pyproject.toml"],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
    ).stdout.split()
    with tempfile.TemporaryDirectory() as tmp:
        for f in files:
            if (ROOT / f).is_file():
                (Path(tmp) / f).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(ROOT / f, Path(tmp) / f)
        subprocess.run([sys.executable, "-m", "ruff", "format", "-q", "."], cwd=tmp, check=True)
        long = []
        for f in files:
            if f.endswith(".py") and (Path(tmp) / f).is_file():
                n = len((Path(tmp) / f).read_text(encoding="utf-8").splitlines())
                if n >= LIMIT:
                    before = len((ROOT / f).read_text(encoding="utf-8").splitlines())
                    long.append(f"{f}: {before} lines, {n} after ruff format")
    for line in long:
        print(line)
    print(
        f"{len(long)} Python file(s) of {LIMIT}+ lines after ruff format "
        f"({len([f for f in files if f.endswith('.py')])} checked)"
    )
    return 1 if long else 0


if __name__ == "__main__":
    sys.exit(main())
