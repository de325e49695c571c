"""The commands' JSON for fixed seeds equals the stored golden result bit for bit (every float equal).

The goldens (tests/golden/*.json) were written by tests/golden/make_golden.py from the code before a
restructuring that must change no result; the cases and what is dropped (wall-clock fields, the
machine, temporary paths) are in that script.  A deliberate change of a result regenerates its case
(``python tests/golden/make_golden.py CASE``) in the same commit, which says why.

Exactly equal on the machine type a golden was written on (``tests/golden/machine.json``); XLA
compiles for the host's vector instructions, so on another CPU type floats are compared to within
``ULPS`` units in the last place and the test says so in a warning (measured: the tune case differs by
1 ulp in one value between the machine it was first written on and an AVX2 host without AVX-512;
every other case is equal).
"""

from __future__ import annotations

import importlib.util
import json
import math
import warnings
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("make_golden", HERE / "golden" / "make_golden.py")
assert _spec is not None and _spec.loader is not None
make_golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_golden)


ULPS = 4


def _close(a, b, ulps):
    if ulps == 0 or not (isinstance(a, float) and isinstance(b, float)):
        return a == b
    return a == b or abs(a - b) <= ulps * math.ulp(max(abs(a), abs(b)))


def _differences(a, b, where="", ulps=0):
    """Paths at which ``a`` and ``b`` differ (type or value; floats exactly, or to ``ulps``)."""
    if type(a) is not type(b):
        return [f"{where}: {type(a).__name__} {a!r} != {type(b).__name__} {b!r}"]
    if isinstance(a, dict):
        out = [f"{where}.{k}: missing in {'new' if k in a else 'golden'}" for k in sorted(set(a) ^ set(b))]
        for k in a:
            if k in b:
                out += _differences(a[k], b[k], f"{where}.{k}", ulps)
        return out
    if isinstance(a, list):
        if len(a) != len(b):
            return [f"{where}: length {len(a)} != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _differences(x, y, f"{where}[{i}]", ulps)]
    return [] if _close(a, b, ulps) else [f"{where}: {a!r} != {b!r}"]


@pytest.mark.parametrize("case", make_golden.CASES)
def test_json_equals_the_golden_bit_for_bit(case, tmp_path):
    golden = json.loads(make_golden.golden_path(case).read_text())
    new = json.loads(json.dumps(make_golden.run_case(case, tmp_path), allow_nan=False))
    here, there = make_golden.machine_fingerprint(), make_golden.golden_machine(case)
    ulps = 0 if here == there else ULPS
    if ulps:
        warnings.warn(f"tests/golden/{case}.json was written on {there}, this is {here}: floats compared to "
                      f"within {ulps} ulp, not bit for bit (XLA compiles for the host's vector instructions)")
    diffs = _differences(golden, new, ulps=ulps)
    assert not diffs, f"{len(diffs)} difference(s) from tests/golden/{case}.json, first: " + "; ".join(diffs[:8])


def test_the_comparison_sees_a_one_ulp_change():
    import numpy as np

    x = 0.1 + 0.2
    assert _differences({"a": [1, {"b": x}]}, {"a": [1, {"b": float(np.nextafter(x, 1.0))}]})
    assert _differences({"a": 1}, {"a": 1.0}) and _differences({"a": 1}, {"a": 1, "b": 2})
    assert not _differences({"a": [1.5, "s", None, True]}, {"a": [1.5, "s", None, True]})


def test_the_other_machine_comparison_sees_more_than_its_ulps():
    x = 3692465.482028878
    near, far = x + ULPS * math.ulp(x), x + (ULPS + 1) * math.ulp(x)
    assert not _differences([x], [near], ulps=ULPS) and _differences([x], [far], ulps=ULPS)
    assert _differences([1], [2], ulps=ULPS) and _differences(["a"], ["b"], ulps=ULPS)
