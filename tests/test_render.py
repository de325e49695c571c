"""The measured tables of README and docs are what their results files give.

`benchmarks/render.py --check` regenerates every `<!-- render:NAME -->` block from
`benchmarks/results/*.json` and lists each block whose text differs; this test fails on any.  A
second test edits one number inside a rendered table (in a copy) and checks that the check sees it,
so the first test cannot pass by comparing nothing.
"""

import importlib.util
import json
import re
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_render(root=ROOT):
    name = f"render_under_test_{abs(hash(str(root)))}"
    spec = importlib.util.spec_from_file_location(name, root / "benchmarks" / "render.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up while the file executes
    spec.loader.exec_module(mod)
    return mod


def test_every_rendered_block_matches_its_results_file():
    render = load_render()
    problems = render.process(check=True)
    assert problems == [], "stale or broken rendered blocks (run python benchmarks/render.py):\n" + "\n".join(problems)


def test_blocks_are_present_in_readme_and_docs():
    render = load_render()
    text = "\n".join(p.read_text() for p in render.documents())
    marker = re.compile(r"^<!-- render:([\w.-]+) -->$", re.M)
    names = set(marker.findall(text))
    assert "fig10" in marker.findall((ROOT / "README.md").read_text())
    assert names == set(render.BLOCKS)


def test_check_sees_a_changed_number_and_a_changed_result(tmp_path):
    # A copy of the repository's documents and results; change one measured cell, then one JSON value.
    for rel in ["README.md", "docs", "benchmarks/render.py", "benchmarks/results"]:
        src, dst = ROOT / rel, tmp_path / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        (shutil.copytree if src.is_dir() else shutil.copy2)(src, dst)
    render = load_render(tmp_path)
    # Dates come from git in the repository; the copy has none, so the check keeps the documents' dates.
    assert render.process(check=True) == []
    readme = tmp_path / "README.md"
    text = readme.read_text()
    body = text[text.index("<!-- render:fig10 -->"):text.index("<!-- /render:fig10 -->")]
    m = re.search(r"\| (\d+\.\d) % \[", body)
    changed = body.replace(m.group(0), f"| {float(m.group(1)) + 0.1:.1f} % [", 1)
    readme.write_text(text.replace(body, changed))
    assert render.process(check=True) == ["README.md: block 'fig10' differs from montecarlo.json"]
    readme.write_text(text)
    res = tmp_path / "benchmarks" / "results" / "memory.json"
    data = json.loads(res.read_text())
    data["rows"][0]["peak_rss_mib"] += 10.0
    res.write_text(json.dumps(data))
    stale = render.process(check=True)
    assert stale and all("'memory' differs from memory.json" in p for p in stale)
