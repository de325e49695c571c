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


# --- no measured number outside a rendered block -------------------------------------------------
# A number with a unit (benchmarks/render.py: UNITS) in README.md or docs/*.md, outside a rendered block,
# fenced/indented code, inline code and link targets, must be specification or configuration: listed
# here with why.  Anything measured goes into a results file and a rendered block instead.
SPEC_EVERYWHERE = {
    "95 %": "the confidence level of every interval the project reports",
    "8 kHz": "the paper's servo rate (sim.servo_rate_hz)",
    "125 µs": "the servo period at 8 kHz",
    "154 ms": "the paper's move duration (profile configuration)",
    "±20 %": "the feedforward mass error's spread (configuration)",
    "4 N/µm": "the deployed controller's σ̂ (configuration)",
    "10 ms": "the deployed controller's τ_d (configuration); τ_d grid value",
    "4 to 16 N/µm": "the fleet's σ range (configuration)",
    "16 N/µm": "the top of the fleet's and Table I's σ range (configuration)",
    "8 N/µm": "σ of a simulated log (configuration of the bundled/benchmark logs)",
    "6.3 N/µm": "σ of validate_targets' simulated logs (configuration)",
    "1 s": "the default record length (sim.record_s)",
    "0.5 s": "validate_targets' dwell (configuration)",
    "188 ms": "the paper's Fig. 5 example (the paper's number)",
    "342 ms": "the paper's Fig. 5 example (the paper's number)",
    "80.5–87.4 %": "the paper's reported reduction range (the paper's number)",
    "80.5 %": "the paper's reported reduction range (the paper's number)",
    "87.4 %": "the paper's reported reduction range (the paper's number)",
    "1000×": "the substep factor of a test reference (configuration of the test)",
}
SPEC_IN = {
    "docs/fleet.md": {
        "99.9 %": "issue 6's float32 agreement criterion (specification)",
        "128 kB": "(n_steps + 1) × 16 bytes at 8 kHz and 1 s: the formula evaluated",
        "16 kB": "2048 float64 = 4096 float32 per array: block size arithmetic",
        "512 … 4096 ×": "the block widths tried (configuration)",
    },
    "docs/mcap.md": {
        "64 MiB": "the chunk bound's floor (CHUNK_FLOOR_BYTES)", "100 ×": "the chunk bound's ratio (CHUNK_MAX_RATIO)",
        "1 MiB": "writers' default chunk size (configuration)", "4 MiB": "large-message writers' chunk size",
        "16 MiB": "a chunk size benchmarked (configuration)", "16×": "64 MiB / 4 MiB: the floor's margin by arithmetic",
        "131 KB": "the hostile test file's size (test construction)", "4 GiB": "what it declares (test construction)",
        "1.5 KB": "the many-chunk test file's chunks (test construction)", "48 MiB": "its messages (test construction)",
        "14 GiB": "its total (test construction)", "480 KB": "its size (test construction)",
        "+1 GiB": "the address-space limit of the memory tests (test configuration)",
    },
    "docs/model-choice.md": {"1 %": "the model check's threshold (configuration)",
                             "0.1 %": "the choice rule's threshold (configuration)"},
    "docs/model.md": {"13 ms": "the integral time k_P/k_I of the configured gains (arithmetic on configuration)"},
    "docs/paper.md": {
        "4 ms": "Table I's τ_d; a τ_d grid value", "10 µs": "the RK4 step h (configuration)",
        "0.29 ms": "π/√(2σ*(1+δ)/m) at δ = 10 from Table I (arithmetic on the paper's parameters)",
        "30 ms": "the horizon of the solve_ivp comparison (test configuration)",
        "40 ms": "the horizon rule's start (configuration)", "2 s": "the horizon rule's cap (configuration)",
        "400 ms": "the δ × τ_d map's horizon (configuration)", "80 ms": "--fast's horizon (configuration)",
        "3 ×": "--fast's map grid (configuration)",
        "1 ms": "τ_d grid value of the map", "≤ 2 ms": "τ_d grid values of the map", "3 ms": "τ_d grid value",
        "4–8 ms": "τ_d grid values", "≤ 6 ms": "τ_d grid values", "20 ms": "τ_d grid value",
    },
    "docs/robustness.md": {
        "2 ms": "τ_d grid value", "4 ms": "τ_d grid value", "25 ms": "τ_d grid value",
        "±30 %": "the ε range of the grid (configuration)", "25×": "the roughness factor of a test profile (test configuration)",
        "5 %": "the overview's ✗ threshold (specification)", "≥ 50 %": "the criterion 'it holds' (specification)",
        "±5 %": "the --trials default's precision target (specification)",
    },
    "docs/tune.md": {"3 … 25 ms": "the τ_d sweep's range (configuration)",
                     "8×": "(σ̂ + k_P)/τ_d over the factory k_I at the paper's setting (arithmetic on configuration)",
                     "≤ 4×": "issue 23's gradient-cost target (specification)"},
    "docs/identification.md": {
        "0.15 ×": "the derivative cutoff's default (configuration)", "1.2 kHz": "0.15 × 8 kHz: the default cutoff",
        "> 1.2 kHz": "a test's assertion (specification)", "1 kHz": "a log rate (configuration)",
        "≈ 1 kHz": "√(2σ/m)/2π of the stiff light stage's configured σ, m (arithmetic)",
        "3.2 kHz": "8/3 × 1.2 kHz: the widest drive candidate (configuration)", "20 kHz": "a fuzz range's end (configuration)",
        "24 N/µm": "σ of the stiff light stage (configuration)", "0.8 N/µm": "k_P of the logs' PID (configuration)",
        "0.25 s": "the logs' dwell (configuration)", "125 s": "1,000,000 samples at 8 kHz (arithmetic)",
        "0–5 %": "the fuzz's force-noise range (configuration)", "12.5 %": "the padding grid's bound (arithmetic: 1/8)",
        "> 5 %": "a threshold of the initial guess (configuration)", "> 50 %": "a check's threshold (configuration)",
        "10 %": "a start's jitter (configuration)", "1 %": "a threshold or a test's tolerance (specification)",
        "5 %": "a test's injected misfit (test construction)", "27 %": "issue 21's real log's force error (the issue's number)",
        "≥ 90 %": "the coverage target (specification)", "90 %": "the coverage target (specification)",
        "±1 %": "issue 10's σ target", "±0.5 %": "issue 10's F_C and m targets", "3 %": "a test's tolerance",
        "> 3 %": "a test's assertion (specification)", "12×": "a test's start offset (test construction)",
        "0.6 %": "P(a correct 95 % interval misses in > 2 of 8): binomial arithmetic",
        "4 N/µm": "σ of a coverage setting (configuration)",
        "1.4826 ×": "1/Φ⁻¹(3/4), the MAD of a normal → its standard deviation (a constant)",
        "− 3s": "the fleet band's half-width (specification)", "+ 3s": "the fleet band's half-width (specification)",
        "±3 s": "the fleet band's half-width (specification)", "99.7 %": "a normal's mass within ±3 s (arithmetic)",
        "±3 %": "the fleet example's σ spread (configuration)", "±2 %": "the fleet example's F_C spread (configuration)",
        "1.5×": "the fleet example's worn machine, σ (configuration)", "1.15×": "the fleet example's worn machine, F_C (configuration)",
        "8 to 10 N/µm": "the drift example's σ ramp (configuration)",
        "2 kHz": "a log rate (configuration)", "4–8 kHz": "log rates (configuration)", "1–2 kHz": "log rates (configuration)",
        "1.0 kHz": "√(2σ/m)/2π of the stiff light stage's configured σ, m (arithmetic)",
        "< 1.2 kHz": "below the default derivative cutoff at 8 kHz (0.15 × 8 kHz, configuration)",
        "2 %": "the fit-check runs' threshold and the mass-consistency margin (configuration)",
        "50 %": "a Stribeck level of the fit check's effect truths, F_S/F_C 1.5 (configuration)",
        "0.4 ×": "the simulation-error fit's start cutoff, × the rate (configuration)",
        "8 ms": "the simulation-error windows' length (configuration)",
        "±50 %": "the simulation-error fit's interval-width limit, relative half-width 0.5 (configuration)",
        "4.08 %": "the EMPS benchmark's published inverse-model force error (the publication's number)",
    },
    "docs/validate.md": {
        "10 %": "the settling target (specification)", "3 %": "the slow round-trip test's tolerance (specification)",
        "4.08 %": "the EMPS benchmark's published inverse-model force error (the publication's number)",
    },
}
def _section_of(text: str) -> dict[int, str]:
    heading, out = "", {}
    for i, line in enumerate(text.split("\n"), 1):
        if line.startswith("#"):
            heading = line
        out[i] = heading
    return out


def test_no_measured_number_outside_rendered_blocks():
    render = load_render()
    problems, used = [], set()
    for doc in render.documents():
        rel = str(doc.relative_to(ROOT))
        allowed = {**SPEC_EVERYWHERE, **SPEC_IN.get(rel, {})}
        text = doc.read_text()
        section = _section_of(text)
        for i, t in render.unrendered_numbers(text):
            if t in allowed:
                used.add((rel, t) if t in SPEC_IN.get(rel, {}) else ("*", t))
                continue
            problems.append(f"{rel}:{i} ({section[i] or 'top'}): {t}")
    assert problems == [], ("numbers with a unit outside rendered blocks (render them from a results file, or list "
                            "specification/configuration in tests/test_render.py):\n" + "\n".join(problems))
    listed = {("*", t) for t in SPEC_EVERYWHERE} | {(rel, t) for rel, per in SPEC_IN.items() for t in per}
    assert listed - used == set(), f"allow-list entries no document uses (remove them): {sorted(listed - used)}"


def test_number_scan_sees_a_measured_number_and_skips_blocks_and_code():
    render = load_render()
    text = ("The run took 12.5 s and used 3–4 GB; x = 1e−4 ms; `took 9 s`; [a](b_2%.md)\n"
            "<!-- render:x -->\ninside 7.5 s\n<!-- /render:x -->\n```\nfenced 8 s\n```\n    indented 9 ms\n"
            "ratio 2.3× and σ 8 N/µm at 1,000 kHz, +4.5 %, v2.0 and 0.6.0, 5 mm, a 64-lane group\n")
    hits = render.unrendered_numbers(text)
    assert hits == [(1, "12.5 s"), (1, "3–4 GB"), (1, "1e−4 ms"), (9, "2.3×"), (9, "8 N/µm"), (9, "1,000 kHz"),
                    (9, "+4.5 %")]
    entries = [*SPEC_EVERYWHERE, *(t for per in SPEC_IN.values() for t in per)]
    dead = [t for t in entries if [h for _, h in render.unrendered_numbers(t)] != [t]]
    assert dead == [], f"allow-list entries the scan never produces: {dead}"
