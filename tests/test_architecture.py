"""docs/architecture.md's generated module map matches the code; no import circles, no forbidden arrows."""

from __future__ import annotations

import functools
import importlib.util
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


@functools.lru_cache(maxsize=1)
def _gen():
    spec = importlib.util.spec_from_file_location("gen_architecture", REPO / "scripts" / "gen_architecture.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_generated_module_map_matches_the_code():
    gen = _gen()
    doc = (REPO / "docs" / "architecture.md").read_text(encoding="utf-8")
    assert gen.BEGIN in doc and gen.END in doc
    assert gen.splice(doc, gen.render()) == doc, "run: python scripts/gen_architecture.py"


def test_no_import_circles():
    gen = _gen()
    assert gen.circles(gen.import_graph()) == []


def test_no_forbidden_arrows():
    gen = _gen()
    graph = gen.import_graph()
    assert gen.forbidden_arrows(graph) == []
    assert "sim_bridge.modes" in graph["sim_bridge.commander"]  # the graph is really read from the code


def _write(root: Path, rel: str, text: str) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")


def test_checks_catch_a_circle_an_arrow_and_a_stale_map(tmp_path):
    gen = _gen()
    for pkg in ("hett_uav", "hett_uav/onboard", "hett_uav/citynav", "sim_bridge"):
        _write(tmp_path, f"{pkg}/__init__.py", "")
    _write(tmp_path, "hett_uav/onboard/a.py", '"""A."""\ndef f():\n    from sim_bridge import b\n')
    _write(tmp_path, "sim_bridge/b.py", '"""B."""\nfrom hett_uav.citynav.c import x\n')
    _write(tmp_path, "hett_uav/citynav/c.py", '"""C."""\nfrom typing import TYPE_CHECKING\n'
                                              'if TYPE_CHECKING:\n    from hett_uav.onboard import a\n'
                                              'from . import d\n')
    _write(tmp_path, "hett_uav/citynav/d.py", '"""D."""\nimport hett_uav.citynav.c\n')
    graph = gen.import_graph(tmp_path)
    assert graph["hett_uav.onboard.a"] == {"sim_bridge.b"}  # lazy imports count
    assert graph["hett_uav.citynav.c"] == {"hett_uav.citynav.d"}  # TYPE_CHECKING ones do not
    assert gen.circles(graph) == [["hett_uav.citynav.c", "hett_uav.citynav.d"]]
    assert gen.forbidden_arrows(graph) == ["hett_uav.onboard.a -> sim_bridge.b"]
    _write(tmp_path, "docs/architecture.md", "# Map\n\nhand-written\n")
    found = gen.problems(tmp_path)
    assert any("out of date" in p for p in found) and any("forbidden import" in p for p in found)
    doc = gen.splice("# Map\n\nhand-written\n", gen.render(tmp_path))
    assert doc.startswith("# Map\n\nhand-written\n") and "`hett_uav.onboard.a` | A. | `sim_bridge.b`" in doc
