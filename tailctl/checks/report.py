"""A check's verdict, printed for the person at the bench and saved as JSON + Markdown."""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class CheckResult:
    check: str
    passed: bool
    summary: str
    figures: dict[str, Any] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    config_hash: str = ""
    sim: bool = False
    date: str = field(default_factory=lambda: time.strftime("%Y-%m-%dT%H:%M:%S%z"))

    @property
    def verdict(self) -> str:
        return "PASS" if self.passed else "FAIL"

    def lines(self) -> list[str]:
        where = " (twin)" if self.sim else ""
        out = [f"{self.verdict} {self.check}{where}: {self.summary}"]
        out += [f"  FAIL: {p}" for p in self.problems]
        out += [f"  note: {n}" for n in self.notes]
        return out

    def markdown(self) -> str:
        rows = "\n".join(f"| {k} | {json.dumps(v)} |" for k, v in self.figures.items())
        problems = "".join(f"- {p}\n" for p in self.problems) or "- none\n"
        notes = "".join(f"- {n}\n" for n in self.notes)
        return (
            f"# {self.check}: {self.verdict}\n\n{self.summary}\n\n"
            f"- date: {self.date}\n- config: {self.config_hash}\n"
            f"- bench: {'digital twin' if self.sim else 'hardware'}\n\n"
            f"## Problems\n\n{problems}\n"
            + (f"## Notes\n\n{notes}\n" if notes else "")
            + f"## Figures\n\n| figure | value |\n|---|---|\n{rows}\n"
        )


def _atomic_write(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def save(result: CheckResult, out_dir: Path) -> tuple[Path, Path]:
    """Write ``<check>-<date>.json`` and ``.md`` side by side."""
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{result.check}-{time.strftime('%Y%m%d-%H%M%S')}"
    json_path, md_path = out_dir / f"{stem}.json", out_dir / f"{stem}.md"
    data = asdict(result) | {"verdict": result.verdict}
    _atomic_write(json_path, json.dumps(data, indent=2, default=float) + "\n")
    _atomic_write(md_path, result.markdown())
    return json_path, md_path
