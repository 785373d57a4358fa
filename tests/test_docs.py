"""The generated configuration reference: current with the config dataclasses, and its
generator's reading of types, defaults and field docstrings."""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"


@pytest.fixture(scope="module")
def gen():
    spec = importlib.util.spec_from_file_location("gen_config_reference",
                                                  DOCS / "gen_config_reference.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve the module's annotations through it
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


def test_committed_page_is_current(gen):
    page = DOCS / "configuration.md"
    assert page.is_file(), "docs/configuration.md is missing: run docs/gen_config_reference.py"
    assert page.read_text(encoding="utf-8") == gen.render(), (
        "docs/configuration.md is stale (the config dataclasses changed): "
        "run python docs/gen_config_reference.py and commit the page")


def test_check_flags_a_stale_page(gen, tmp_path, capsys):
    page = tmp_path / "configuration.md"
    page.write_text(gen.render(), encoding="utf-8")
    assert gen.main(["--check", "--page", str(page)]) == 0
    page.write_text(gen.render().replace("| `tsdf.voxel_size` |", "| `tsdf.voxel` |"),
                    encoding="utf-8")
    assert gen.main(["--check", "--page", str(page)]) == 1
    err = capsys.readouterr().err
    assert "is stale" in err and "gen_config_reference.py" in err and "tsdf.voxel" in err


@dataclass
class _Inner:
    """A nested section."""

    scale: float = 0.5
    """How much, in (0, 1]."""


@dataclass
class _Outer:
    """The root of a small tree."""

    mode: Literal["fast", "exact"] = "fast"
    """Which way; a pipe | and <tags> stay text."""
    limit: int | None = None
    """Optional limit."""
    size: tuple[int, int] = (4, 8)
    """Height and width."""
    names: list[str] = field(default_factory=lambda: ["a", "b"])
    """From a factory."""
    inner: _Inner = field(default_factory=lambda: _Inner(scale=0.25))
    """The inner section, as a factory makes it."""
    bare: bool = True


def test_walk_reads_types_defaults_and_docstrings(gen):
    sections = []
    gen.walk(_Outer(), "", "", sections)
    assert [s.path for s in sections] == ["", "inner"]
    rows = {key: (kind, default, doc) for key, kind, default, doc in sections[0].rows}
    assert rows["mode"] == ('Literal["fast", "exact"]', "fast",
                            "Which way; a pipe | and <tags> stay text.")
    assert rows["limit"] == ("Optional[int]", "null", "Optional limit.")
    assert rows["size"] == ("tuple[int, int]", "[4, 8]", "Height and width.")
    assert rows["names"] == ("list[str]", "[a, b]", "From a factory.")
    assert rows["bare"] == ("bool", "true", "")
    assert sections[1].lead == "The inner section, as a factory makes it."
    assert sections[1].rows == [("inner.scale", "float", "0.25", "How much, in (0, 1].")]


def test_prose_escapes_markup_outside_code_spans(gen):
    text = gen.prose("a | b, <run>/x, 2*3 and ``{k: v}``\n    on two lines")
    assert text == "a \\| b, &lt;run&gt;/x, 2\\*3 and `{k: v}` on two lines"
