"""The documentation's code runs as written (documentation is part of the product).

- Every ```python block of README.md and docs/MIGRATING.md runs, in order, in one namespace
  per file, against a live service on a free loopback port (the blocks say
  ``tcp/127.0.0.1:7447``, the default; the test substitutes its port).
- The device walkthrough of docs/PROTOCOL.md runs step by step against the same service
  (its ``tcp/router:7447`` substituted; ``measurements()`` is the device's own loop, so the
  test supplies one). PROTOCOL.md's other blocks are checked by test_protocol_doc.py.
- Every ``wynda …`` line of a ```bash block parses with the real argument parser: commands and
  flags the docs show exist (running them is the job of test_cli*.py and test_demo.py).
"""

from __future__ import annotations

import re
import shlex
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _live import free_port

from service import ServiceSettings, WyndaService
from wynda.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def blocks(path: Path, language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", path.read_text(), flags=re.S)


@pytest.fixture(scope="module")
def endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = ServiceSettings(listen=[endpoint], data_dir=tmp_path_factory.mktemp("data"))
    with WyndaService(settings):
        yield endpoint


def run_blocks(name: str, code: list[str], namespace: dict[str, Any]) -> None:
    for index, block in enumerate(code):
        # Our own files, not network input.
        exec(compile(block, f"{name}[{index}]", "exec"), namespace)


def test_readme_python_blocks_run(endpoint: str, capsys: pytest.CaptureFixture[str]) -> None:
    code = [block.replace("tcp/127.0.0.1:7447", endpoint)
            for block in blocks(ROOT / "README.md", "python")]
    assert len(code) >= 2
    run_blocks("README.md", code, {})
    out = capsys.readouterr().out
    assert "first update at seq" in out
    assert out.count("x1' =") == 2  # the client's model and the engine's own fit
    assert "x3' =" in out


def test_migrating_python_blocks_run(capsys: pytest.CaptureFixture[str]) -> None:
    code = blocks(ROOT / "docs" / "MIGRATING.md", "python")
    assert code
    run_blocks("MIGRATING.md", code, {})
    assert "(2,)" in capsys.readouterr().out


def test_protocol_walkthrough_runs_against_the_service(endpoint: str,
                                                       capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    text = (ROOT / "docs" / "PROTOCOL.md").read_text()
    walkthrough = text[text.index("## Walkthrough"):]
    walkthrough = walkthrough[:walkthrough.index("\n## ", 5)]
    code = [block.replace("tcp/router:7447", endpoint)
            for block in re.findall(r"```python\n(.*?)```", walkthrough, flags=re.S)]
    assert len(code) >= 4

    def measurements() -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
        """The walkthrough's spring-mass device: 200 samples of a forced oscillator."""
        x, dt = np.array([1.0, 0.0]), 0.01
        for k in range(200):
            u = np.array([np.sin(3.0 * k * dt)])
            yield k * dt, x.copy(), u
            x = x + dt * np.array([x[1], -84.0 * x[0] - 0.5 * x[1] + u[0]])

    namespace: dict[str, Any] = {"measurements": measurements}
    try:
        for index, block in enumerate(code):
            if "for reply in session.get(keys.plant_key(plant, \"model\")" in block:
                time.sleep(1.0)  # let the service apply what step 2 sent
            exec(compile(block, f"PROTOCOL.md walkthrough[{index}]", "exec"), namespace)
        assert namespace["next_seq"] == 0  # a fresh plant
        out = capsys.readouterr().out
        assert "x2' =" in out  # step 3 printed the model's equations
    finally:
        if "session" in namespace:
            namespace["session"].close()


def test_every_documented_wynda_command_parses() -> None:
    parser = build_parser()
    lines = []
    for path in DOCS:
        for block in blocks(path, "bash"):
            for line in block.splitlines():
                words = shlex.split(line, comments=True)
                for start, word in enumerate(words):
                    if word.endswith("wynda") and len(words) > start + 1:
                        lines.append((path.name, words[start + 1:]))
                        break
    assert len(lines) >= 8
    for name, argv in lines:
        try:
            parser.parse_args(argv)
        except SystemExit as exc:
            raise AssertionError(f"{name}: `wynda {' '.join(argv)}` does not parse") from exc


def test_local_links_and_images_exist() -> None:
    for path in DOCS:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", path.read_text()):
            if "://" in target:
                continue
            assert (path.parent / target).exists(), f"{path.name}: {target} does not exist"
