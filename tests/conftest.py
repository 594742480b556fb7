"""Fixtures shared by several test modules."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """No WYNDA_* variable of the developer's shell leaks in; relative paths land in tmp_path."""
    for name in list(os.environ):
        if name.upper().startswith("WYNDA_"):
            monkeypatch.delenv(name)
    monkeypatch.chdir(tmp_path)
