"""Every ```python block of docs/api.md runs, in order, in one namespace, in a temporary directory
(the repository's data/ linked in, so an example may read data/example.mcap)."""

import os
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def python_blocks(path):
    return re.findall(r"^```python\n(.*?)^```", path.read_text(), flags=re.S | re.M)


def test_every_python_example_in_docs_api_runs(tmp_path, monkeypatch):
    blocks = python_blocks(ROOT / "docs" / "api.md")
    assert len(blocks) >= 5
    (tmp_path / "data").symlink_to(ROOT / "data")
    monkeypatch.chdir(tmp_path)
    ns = {"__name__": "__docs__"}
    for i, code in enumerate(blocks):
        exec(compile(code, f"docs/api.md, python block {i + 1}", "exec"), ns)  # noqa: S102 - our own docs
    assert (tmp_path / "fig10.png").stat().st_size > 1000 and (tmp_path / "results.json").exists()
    assert os.path.exists(tmp_path / "traces.png")
