"""The results every benchmark script can hand to the report (``python -m bench``).

A script that is given ``--json PATH`` writes one `Results` document there besides printing its
own table; ``--plots DIR`` is where it saves its PNGs (named ``bench-<script>-<what>.png``).
`bench/run_all.py` runs the scripts as separate processes and renders their documents into
docs/BENCHMARKS.md, so a figure is measured once and shown the same way in the terminal and in
the report.

The document is plain JSON (no pickles) so that a report can be rebuilt, diffed and checked by a
test without re-running anything:

    {"bench": "engine", "title": "...", "command": "python bench/engine.py --quick",
     "how": "median of 3 interleaved runs, [min-max]", "elapsed_s": 12.3,
     "sections": [{"title": "...", "peers": ["pywynda"],
                   "rows": [{"figure": "step (2, 6)", "wynda": "1.2 µs [1.1-1.4]",
                             "peers": {"pywynda": "20 µs"}, "ratio": "0.06", "target": "≤ 0.35",
                             "verdict": "pass", "value": 1.2e-6}]}],
     "plots": ["bench-engine-scaling.png"], "notes": ["..."]}

``verdict`` is "pass", "FAIL" or "" (no target); ``value`` is the row's wynda figure as a number
in SI units (or null), for tests and plots.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

VERDICTS = ("pass", "FAIL", "")


@dataclass
class Row:
    figure: str
    wynda: str
    peers: dict[str, str] = field(default_factory=dict)
    ratio: str = ""
    target: str = ""
    verdict: str = ""
    value: float | None = None
    #: The target as a number in the units of `value`, and whether it is a maximum ("max":
    #: value ≤ limit) or a minimum ("min"); lets the report say by how much a target is missed.
    limit: float | None = None
    sense: str = "max"

    def __post_init__(self) -> None:
        if self.verdict not in VERDICTS:
            raise ValueError(f"verdict must be one of {VERDICTS}, got {self.verdict!r}")
        if self.sense not in ("max", "min"):
            raise ValueError(f"sense must be 'max' or 'min', got {self.sense!r}")
        if self.value is not None and not math.isfinite(self.value):
            self.value = None  # JSON has no NaN; a missing figure is null

    def missed_by(self) -> str:
        """How far a FAIL row is from its target, when both are numbers ("" otherwise)."""
        if self.verdict != "FAIL" or self.value is None or not self.limit:
            return ""
        factor = self.value / self.limit
        if self.sense == "max":
            return f"{factor:.2f}× the maximum"
        return f"{factor:.0%} of the minimum"


@dataclass
class Section:
    title: str
    peers: list[str] = field(default_factory=list)
    rows: list[Row] = field(default_factory=list)
    #: The heading of the measured column (wynda's figure, or e.g. "msgpack" when the peers
    #: are other ways of doing the same in wynda).
    column: str = "wynda"

    def row(self, figure: str, wynda: str, *, peers: dict[str, str] | None = None,
            ratio: str = "", target: str = "", ok: bool | None = None,
            value: float | None = None, limit: float | None = None, sense: str = "max") -> Row:
        """Append a row; `ok` None means the figure has no target."""
        verdict = "" if ok is None else ("pass" if ok else "FAIL")
        r = Row(figure, wynda, dict(peers or {}), ratio, target, verdict, value, limit, sense)
        for name in r.peers:
            if name not in self.peers:
                self.peers.append(name)
        self.rows.append(r)
        return r


@dataclass
class Results:
    bench: str
    title: str
    command: str
    how: str = ""
    elapsed_s: float = 0.0
    sections: list[Section] = field(default_factory=list)
    plots: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def section(self, title: str, peers: list[str] | None = None,
                column: str = "wynda") -> Section:
        s = Section(title, list(peers or []), column=column)
        self.sections.append(s)
        return s

    @property
    def failed(self) -> list[Row]:
        return [r for s in self.sections for r in s.rows if r.verdict == "FAIL"]

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(asdict(self), indent=1, ensure_ascii=False) + "\n",
                        encoding="utf-8")

    @classmethod
    def load(cls, path: Path) -> Results:
        raw: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
        sections = [Section(s["title"], list(s["peers"]), [Row(**r) for r in s["rows"]],
                            s.get("column", "wynda"))
                    for s in raw.pop("sections")]
        return cls(**raw, sections=sections)


def add_output_args(parser: argparse.ArgumentParser) -> None:
    """The options every script shares: its size mode and where its results go."""
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="a few minutes at most")
    mode.add_argument("--tiny", action="store_true",
                      help="seconds: only checks that the script still runs (for the test)")
    parser.add_argument("--json", type=Path, metavar="PATH",
                        help="also write the results as JSON here (for python -m bench)")
    parser.add_argument("--plots", type=Path, metavar="DIR",
                        help="save PNG plots into this directory")


def command_line() -> str:
    """How this script was invoked, for the report's "how it was measured" (without the output
    options, which do not change what is measured)."""
    script = Path(sys.argv[0])
    with contextlib.suppress(ValueError):
        script = script.resolve().relative_to(Path.cwd())
    args, skip = [], False
    for arg in sys.argv[1:]:
        if skip:
            skip = False
        elif arg in ("--json", "--plots"):
            skip = True
        elif not arg.startswith(("--json=", "--plots=")):
            args.append(arg)
    return " ".join(["python", str(script), *args])


def mode_name(args: argparse.Namespace) -> str:
    return "tiny" if args.tiny else ("quick" if args.quick else "full")
