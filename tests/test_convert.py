"""``niasa convert``: CSV, .npy/.npz and MATLAB .mat tables -> MCAP stage logs, read back by load_log.

References: the numbers each test file was written with (NumPy's own text/array writers and
``scipy.io.savemat`` / ``scipy.io.loadmat`` as independent writer and reader of MAT-files), and the
committed ``data/emps.mcap`` for the EMPS converter.
"""

from __future__ import annotations

import importlib.util
import os
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from identification import load_log
from identification._mat5 import read_mat
from identification.convert import convert, encoder_step
from niasa_jax.cli import main as cli_main
from niasa_jax.errors import NiasaError

ROOT = Path(__file__).resolve().parent.parent
EMPS_MCAP = ROOT / "data" / "emps.mcap"


def _emps_dir() -> Path | None:
    """The shared EMPS folder: ``shared/data/emps`` beside the repository or beside any folder above it."""
    for parent in ROOT.parents:
        d = parent / "shared" / "data" / "emps"
        if (d / "EMPS_train.csv").is_file():
            return d
    return None


EMPS_DIR = _emps_dir()
needs_emps = pytest.mark.skipif(EMPS_DIR is None, reason="../shared/data/emps not present")
GTAU = 35.15065


def _stage(n: int = 400, seed: int = 0, rate: float = 2000.0):
    """Seeded samples in a scope's units: time [ms], position [mm], force [kN], command [mm]."""
    rng = np.random.default_rng(seed)
    t_ms = np.arange(n) * (1e3 / rate)
    counts = np.cumsum(rng.integers(-3, 4, n))
    x_mm = counts * 2.2e-3  # a 2.2 um encoder
    f_kn = rng.normal(scale=14.0, size=n)
    c_mm = x_mm + rng.normal(scale=1e-3, size=n)
    return t_ms, x_mm, f_kn, c_mm


def _run(argv, capsys):
    code = cli_main(argv)
    out, err = capsys.readouterr()
    return code, out, err


# ----------------------------------------------------------------------------------------------
# round trips


def test_csv_round_trip_units_gap_and_metadata(tmp_path, capsys):
    t_ms, x_mm, f_kn, c_mm = _stage()
    keep = np.r_[0:150, 155:400]  # 5 samples dropped: a gap the log must keep
    csv = tmp_path / "scope.csv"
    with open(csv, "w") as fh:
        fh.write("# drive scope export\n\"time_ms\",\"pos_mm\",\"F_kN\",\"cmd_mm\",\"status\"\n")
        for i in keep:
            fh.write(f"{float(t_ms[i])!r},{float(x_mm[i])!r},{float(f_kn[i])!r},{float(c_mm[i])!r},ok\n")
    out = tmp_path / "log.mcap"
    code, stdout, err = _run(["convert", str(csv), "--out", str(out), "--position", "pos_mm", "--force", "F_kN", "--command", "cmd_mm",
                              "--time-column", "time_ms", "--time-scale", "1e-3", "--position-scale", "1e-3", "--force-scale", "1e3",
                              "--force-timing", "sampled", "--encoder-resolution", "2.2e-6", "--mass", "0.35", "--joint", "axis1",
                              "--name", "rig", "--meta", "operator=lab 3"], capsys)
    assert code == 0, err
    assert "395 samples" in stdout and "1 gap(s)" in stdout
    log = load_log(out)
    np.testing.assert_array_equal(log.position, x_mm[keep] * 1e-3)
    np.testing.assert_array_equal(log.force, f_kn[keep] * 1e3)
    np.testing.assert_array_equal(log.command, c_mm[keep] * 1e-3)
    np.testing.assert_allclose(log.t, (t_ms[keep] - t_ms[0]) * 1e-3, rtol=0, atol=1e-9)
    assert log.sample_rate_hz == pytest.approx(2000.0)
    assert log.segments == ((0, 150), (150, 395))
    assert [(g["index"], g["missing_samples"]) for g in log.gaps] == [(150, 5)]
    st = log.metadata["stage"]
    assert st["force_timing"] == "sampled" and float(st["encoder_resolution_m"]) == 2.2e-6
    assert float(st["moving_mass_kg"]) == 0.35 and st["joint"] == "axis1" and st["name"] == "rig" and st["operator"] == "lab 3"
    assert "servo_rate_hz" not in st  # no --rate-hz: the loader's median step is the rate
    assert "'pos_mm'" in st["position"] and "0.001" in st["position"] and st["source"] == "scope.csv"
    assert load_log(out, joint="axis1").position.size == 395  # every message carries the joint's name


def test_csv_headerless_semicolons_and_rate(tmp_path):
    t_ms, x_mm, f_kn, _ = _stage(n=50, seed=1)
    csv = tmp_path / "raw.txt"
    csv.write_text("".join(f"{float(x)!r}; {float(f)!r}\n" for x, f in zip(x_mm, f_kn)))
    out = tmp_path / "raw.mcap"
    s = convert(csv, out, columns=["x", "f"], position="x", force="f", rate_hz=500.0, position_scale=1e-3)
    log = load_log(out)
    np.testing.assert_array_equal(log.position, x_mm * 1e-3)
    np.testing.assert_array_equal(log.force, f_kn)
    assert log.command is None and not s["command"]
    np.testing.assert_allclose(log.t, np.arange(50) / 500.0, atol=1e-12)
    assert log.metadata["stage"]["servo_rate_hz"] == "500.0"


def test_npz_variables_and_a_column_of_a_matrix(tmp_path):
    t_ms, x_mm, f_kn, c_mm = _stage(n=300, seed=2)
    p = tmp_path / "d.npz"
    np.savez(p, t=(t_ms * 1e-3).reshape(-1, 1), pos=x_mm[None, :], sig=np.stack([f_kn, c_mm], axis=1), note=np.array("hello"))
    out = tmp_path / "d.mcap"
    convert(p, out, position="pos", force="sig[0]", command="sig[1]", time_column="t", position_scale=1e-3, command_scale=1e-3,
            force_scale=1e3, encoder_resolution_m="auto")
    log = load_log(out)
    np.testing.assert_array_equal(log.position, x_mm * 1e-3)
    np.testing.assert_array_equal(log.force, f_kn * 1e3)
    np.testing.assert_array_equal(log.command, c_mm * 1e-3)
    np.testing.assert_allclose(log.t, t_ms * 1e-3, atol=1e-9)
    assert float(log.metadata["stage"]["encoder_resolution_m"]) == 2.2e-6  # auto: one count, 3 figures


def test_npy_2d_with_columns_and_structured(tmp_path, capsys):
    t_ms, x_mm, f_kn, _ = _stage(n=120, seed=3)
    p = tmp_path / "a.npy"
    np.save(p, np.stack([t_ms * 1e-3, x_mm * 1e-3, f_kn], axis=1))
    out = tmp_path / "a.mcap"
    code, _, err = _run(["convert", str(p), "--columns", "t,x,f", "--position", "x", "--force", "f", "--time-column", "t",
                         "--rate-hz", "2000", "--out", str(out)], capsys)
    assert code == 0, err
    log = load_log(out)
    np.testing.assert_array_equal(log.position, x_mm * 1e-3)
    np.testing.assert_array_equal(log.force, f_kn)
    np.testing.assert_array_equal(log.t, np.arange(120) / 2000.0)  # snapped to the grid exactly
    rec = np.zeros(120, dtype=[("position", "f8"), ("force", "f4"), ("command", "f8")])
    rec["position"], rec["force"], rec["command"] = x_mm, f_kn, x_mm + 1e-3
    q = tmp_path / "s.npy"
    np.save(q, rec)
    convert(q, tmp_path / "s.mcap", rate_hz=1000.0, position_scale=1e-3)  # default names; 'command' taken
    log = load_log(tmp_path / "s.mcap")
    np.testing.assert_array_equal(log.force, f_kn.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(log.command, (x_mm + 1e-3) * 1e-3)


@pytest.mark.parametrize("compress", [False, True])
def test_mat_written_by_scipy(tmp_path, compress):
    sio = pytest.importorskip("scipy.io")
    t_ms, x_mm, f_kn, c_mm = _stage(n=257, seed=4)
    p = tmp_path / "scope.mat"
    counts = np.rint(x_mm / 2.2e-3).astype(np.int16)
    sio.savemat(p, {"time": t_ms, "enc": counts, "scope": {"force": f_kn.reshape(-1, 1), "cmd": np.float32(c_mm)},
                    "label": "run 7", "z": np.array([1 + 2j]), "M": np.stack([x_mm, f_kn], axis=1)}, do_compression=compress)
    ref = sio.loadmat(p, squeeze_me=False)
    got = read_mat(str(p))
    for k in ("time", "enc", "M"):
        np.testing.assert_array_equal(got[k].array, ref[k].astype(np.float64))
    np.testing.assert_array_equal(got["scope.force"].array, ref["scope"]["force"][0, 0])
    assert got["label"].array is None and got["label"].why == "char" and got["z"].why == "complex double"
    out = tmp_path / "scope.mcap"
    convert(p, out, position="enc", force="scope.force", command="scope.cmd", time_column="time", time_scale=1e-3,
            position_scale=2.2e-6, command_scale=1e-3, force_scale=1e3, rate_hz=2000.0)
    log = load_log(out)
    np.testing.assert_array_equal(log.position, counts.astype(np.float64) * 2.2e-6)
    np.testing.assert_array_equal(log.force, f_kn * 1e3)
    np.testing.assert_array_equal(log.command, np.float32(c_mm).astype(np.float64) * 1e-3)
    np.testing.assert_array_equal(log.t, np.arange(257) / 2000.0)
    convert(p, tmp_path / "m.mcap", position="M[0]", force="M[1]", rate_hz=2000.0, use_command_column=False)
    np.testing.assert_array_equal(load_log(tmp_path / "m.mcap").force, f_kn)


def test_csv_units_row_and_repeated_unused_names(tmp_path):
    """A PicoScope-like export: a units row, a blank line, two unnamed (empty) columns never used."""
    p = _csv(tmp_path, "Time,A,B,,\n(ms),(mm),(V),,\n\n0,1,2,x,y\n0.5,2,3,x,y\n1.0,4,5,x,y\n", "pico.csv")
    s = convert(p, tmp_path / "p.mcap", position="A", force="B", time_column="Time", time_scale=1e-3, position_scale=1e-3,
                force_scale=2.0, units_row=True)
    log = load_log(tmp_path / "p.mcap")
    np.testing.assert_array_equal(log.position, np.array([1.0, 2.0, 4.0]) * 1e-3)
    np.testing.assert_array_equal(log.force, [4.0, 6.0, 10.0])
    np.testing.assert_allclose(log.t, [0.0, 5e-4, 1e-3], atol=1e-12)
    assert "(unit '(mm)')" in s["stage"]["position"] and "(unit '(ms)')" in s["stage"]["time_note"]


def test_mat_simulink_structure_with_time(tmp_path):
    """Simulink's Scope "structure with time": ScopeData.time and the struct array ScopeData.signals(k).values."""
    sio = pytest.importorskip("scipy.io")
    t_ms, x_mm, f_kn, _ = _stage(n=90, seed=5)
    sig = np.zeros((1, 2), dtype=[("values", "O"), ("label", "O"), ("dimensions", "O")])
    sig[0, 0] = (x_mm.reshape(-1, 1), "x", 1.0)
    sig[0, 1] = (np.stack([f_kn, -f_kn], axis=1), "F", 2.0)
    p = tmp_path / "scope.mat"
    sio.savemat(p, {"ScopeData": {"time": (t_ms * 1e-3).reshape(-1, 1), "signals": sig, "blockName": "model/Scope"}})
    got = read_mat(str(p))
    ref = sio.loadmat(p)["ScopeData"][0, 0]
    np.testing.assert_array_equal(got["ScopeData.signals(2).values"].array, ref["signals"][0, 1]["values"])
    assert got["ScopeData.signals(1).label"].why == "char"
    convert(p, tmp_path / "s.mcap", position="ScopeData.signals(1).values", force="ScopeData.signals(2).values[1]",
            time_column="ScopeData.time", position_scale=1e-3, force_scale=1e3, rate_hz=2000.0)
    log = load_log(tmp_path / "s.mcap")
    np.testing.assert_array_equal(log.position, x_mm * 1e-3)
    np.testing.assert_array_equal(log.force, -f_kn * 1e3)
    np.testing.assert_array_equal(log.t, np.arange(90) / 2000.0)


@needs_emps
def test_mat_reader_on_the_published_emps_file(tmp_path):
    sio = pytest.importorskip("scipy.io")
    path = str(EMPS_DIR / "DATA_EMPS.mat")
    ref = sio.loadmat(path)
    got = read_mat(path)
    assert sorted(got) == sorted(k for k in ref if not k.startswith("__"))
    for k, v in got.items():
        np.testing.assert_array_equal(v.array, ref[k])
    out = tmp_path / "emps_mat.mcap"
    convert(path, out, position="qm", force="vir", command="qg", time_column="t", rate_hz=1000.0, force_scale=GTAU)
    log = load_log(out)
    np.testing.assert_array_equal(log.position, ref["qm"].ravel())
    np.testing.assert_array_equal(log.force, ref["vir"].ravel() * GTAU)
    np.testing.assert_array_equal(log.t, np.arange(24841) / 1000.0)
    # the same signals as the CSV (which prints them to 10-11 significant figures)
    emps = load_log(EMPS_MCAP)
    np.testing.assert_allclose(log.position, emps.position, rtol=0, atol=1e-15)
    np.testing.assert_allclose(log.force, emps.force, rtol=0, atol=1e-7)


# ----------------------------------------------------------------------------------------------
# EMPS: the tool and the command give today's data/emps.mcap


def _tool():
    spec = importlib.util.spec_from_file_location("convert_emps", ROOT / "tools" / "convert_emps.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@needs_emps
def test_emps_tool_reproduces_the_committed_log(tmp_path, capsys):
    ref = load_log(EMPS_MCAP)
    out = tmp_path / "emps.mcap"
    stage = _tool().convert(str(EMPS_DIR / "EMPS_train.csv"), str(out))
    new = load_log(out)
    for f in ("t", "position", "force", "command"):
        np.testing.assert_array_equal(getattr(new, f), getattr(ref, f))
    assert new.metadata == ref.metadata and list(new.metadata["stage"]) == list(ref.metadata["stage"])  # keys, values and order
    assert stage == ref.metadata["stage"]
    assert (new.t0_ns, new.segments, new.gaps, new.sample_rate_hz) == (ref.t0_ns, ref.segments, ref.gaps, ref.sample_rate_hz)
    # the generic command: the same samples, and what it can say about the stage
    out2 = tmp_path / "e.mcap"
    code, _, err = _run(["convert", str(EMPS_DIR / "EMPS_train.csv"), "--position", "qm", "--force", "vir", "--force-scale", repr(GTAU),
                         "--command", "qg", "--time-column", "t", "--rate-hz", "1000", "--encoder-resolution", "auto", "--out", str(out2)], capsys)
    assert code == 0, err
    gen = load_log(out2)
    for f in ("t", "position", "force", "command"):
        np.testing.assert_array_equal(getattr(gen, f), getattr(ref, f))
    for k in ("servo_rate_hz", "encoder_resolution_m", "source_sha256"):
        assert gen.metadata["stage"][k] == ref.metadata["stage"][k]
    assert "force_timing" not in gen.metadata["stage"]  # the committed file has none either (zoh by default)
    assert encoder_step(ref.position) == 5e-8


# ----------------------------------------------------------------------------------------------
# errors: one line, exit 2, naming the file and the column


def _csv(tmp_path, text, name="bad.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


GOOD = "t,x,f\n0,0,1\n0.001,1e-6,2\n0.002,2e-6,3\n"


def _mat73(tmp_path):
    """What MATLAB's save -v7.3 writes: a 512-byte user block with the MAT text header, then HDF5."""
    head = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 ."
    head = head.ljust(116, b" ") + b"\0" * 8 + struct.pack("<H", 0x0200) + b"IM"
    p = tmp_path / "v73.mat"
    p.write_bytes(head.ljust(512, b"\0") + b"\x89HDF\r\n\x1a\n" + b"\0" * 64)
    return p


def _mat_truncated(tmp_path):
    sio = pytest.importorskip("scipy.io")
    p = tmp_path / "cut.mat"
    sio.savemat(p, {"x": np.arange(100.0), "f": np.ones(100)}, do_compression=True)
    p.write_bytes(p.read_bytes()[:-40])
    return p


def _npz_lengths(tmp_path):
    p = tmp_path / "len.npz"
    np.savez(p, x=np.arange(10.0), f=np.arange(9.0))
    return p


CASES = {
    "missing column lists the others": (lambda d: _csv(d, GOOD), ["--position", "pos", "--force", "f", "--rate-hz", "1000"],
                                        ["bad.csv", "'pos'", "position", "'t', 'x', 'f'"]),
    "non-numeric cell names the line": (lambda d: _csv(d, GOOD.replace("1e-6", "1e-6V")), ["--position", "x", "--force", "f", "--rate-hz", "1000"],
                                        ["bad.csv", "'x'", "line 3", "'1e-6V'"]),
    "empty cell": (lambda d: _csv(d, GOOD.replace(",2\n", ",\n")), ["--position", "x", "--force", "f", "--rate-hz", "1000"],
                   ["bad.csv", "'f'", "line 3", "empty"]),
    "ragged row": (lambda d: _csv(d, GOOD + "0.003,3e-6\n"), ["--position", "x", "--force", "f", "--rate-hz", "1000"],
                   ["bad.csv", "line 5", "2 cell(s)", "expected 3"]),
    "NaN": (lambda d: _csv(d, GOOD.replace(",2\n", ",nan\n")), ["--position", "x", "--force", "f", "--rate-hz", "1000"],
            ["bad.csv", "'f'", "NaN", "line 3"]),
    "duplicate time stamp": (lambda d: _csv(d, GOOD.replace("0.002,", "0.001,")), ["--position", "x", "--force", "f", "--time-column", "t"],
                             ["bad.csv", "'t'", "repeats", "line 4"]),
    "time going backwards": (lambda d: _csv(d, GOOD.replace("0.002,", "0.0005,")), ["--position", "x", "--force", "f", "--time-column", "t"],
                             ["bad.csv", "'t'", "backwards", "line 4"]),
    "off the rate's grid": (lambda d: _csv(d, GOOD.replace("0.002,", "0.0024,")), ["--position", "x", "--force", "f", "--time-column", "t", "--rate-hz", "1000"],
                            ["bad.csv", "'t'", "line 4", "periods off"]),
    "no time base": (lambda d: _csv(d, GOOD), ["--position", "x", "--force", "f"], ["bad.csv", "--rate-hz", "--time-column"]),
    "headerless without --columns": (lambda d: _csv(d, "0,1\n1,2\n"), ["--position", "x", "--force", "f", "--rate-hz", "1000"],
                                     ["bad.csv", "--columns", "2 columns"]),
    "mismatched lengths": (_npz_lengths, ["--position", "x", "--force", "f", "--rate-hz", "1000"],
                           ["len.npz", "'f'", "9 samples", "'x'", "10"]),
    "2-D npy without names": (lambda d: (np.save(d / "m.npy", np.zeros((5, 3))), d / "m.npy")[1], ["--rate-hz", "1000"],
                              ["m.npy", "(5, 3)", "--columns"]),
    "MAT v7.3": (_mat73, ["--position", "x", "--force", "f", "--rate-hz", "1000"], ["v73.mat", "v7.3", "HDF5", "-v7"]),
    "damaged MAT": (_mat_truncated, ["--position", "x", "--force", "f", "--rate-hz", "1000"], ["cut.mat", "damaged MAT-file"]),
    "char variable": (lambda d: (pytest.importorskip("scipy.io").savemat(d / "c.mat", {"x": np.arange(3.0), "f": "abc"}), d / "c.mat")[1],
                      ["--position", "x", "--force", "f", "--rate-hz", "1000"], ["c.mat", "'f'", "char", "expected a numeric array"]),
    "units row not declared": (lambda d: _csv(d, "t,x,f\n(s),(m),(N)\n0,0,1\n"), ["--position", "x", "--force", "f", "--rate-hz", "1000"],
                               ["bad.csv", "'x'", "line 2", "--units-row"]),
    "decimal comma": (lambda d: _csv(d, "x;f\n0,5;1\n1,5;2\n"), ["--position", "x", "--force", "f", "--rate-hz", "1000"],
                      ["bad.csv", "'x'", "line 2", "decimal comma"]),
    "a used name twice": (lambda d: _csv(d, "t,x,f,f\n0,0,1,2\n"), ["--position", "x", "--force", "f", "--rate-hz", "1000"],
                          ["bad.csv", "'f'", "2 times", "--columns"]),
    "contradicting metadata": (lambda d: _csv(d, GOOD), ["--position", "x", "--force", "f", "--rate-hz", "1000", "--mass", "2",
                                                         "--meta", "moving_mass_kg=3"], ["--mass", "moving_mass_kg", "'3'"]),
    "unknown suffix": (lambda d: _csv(d, GOOD, "bad.xlsx"), ["--rate-hz", "1000"], ["bad.xlsx", "unknown file kind", "--format"]),
    "missing file": (lambda d: d / "nope.csv", ["--rate-hz", "1000"], ["nope.csv", "no such file"]),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_exit_2(tmp_path, capsys, case):
    make, args, words = CASES[case]
    src = make(tmp_path)
    out = tmp_path / "out.mcap"
    code, stdout, err = _run(["convert", str(src), "--out", str(out), *args], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("niasa: error: "), err
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out.mcap")]  # nothing half-written


def test_library_errors_are_niasa_errors(tmp_path):
    p = _csv(tmp_path, GOOD)
    with pytest.raises(NiasaError, match=r"--force-timing: unknown force timing 'hold'"):
        convert(p, tmp_path / "o.mcap", position="x", force="f", rate_hz=1000.0, force_timing="hold")
    with pytest.raises(NiasaError, match=r"stage.force_timing 'held': expected one of zoh, sampled"):
        convert(p, tmp_path / "o.mcap", position="x", force="f", rate_hz=1000.0, metadata={"force_timing": "held"})
    with pytest.raises(NiasaError, match=r"stage.moving_mass_kg 'heavy': expected a positive number"):
        convert(p, tmp_path / "o.mcap", position="x", force="f", rate_hz=1000.0, metadata={"moving_mass_kg": "heavy"})
    with pytest.raises(NiasaError, match=r"--position-scale must be a finite non-zero number"):
        convert(p, tmp_path / "o.mcap", position="x", force="f", rate_hz=1000.0, position_scale=0.0)


def test_mat_big_endian_written_by_hand(tmp_path):
    """A big-endian ('MI') file, built from the format's definition (scipy writes native order only)."""
    def el(typ, data: bytes) -> bytes:
        return struct.pack(">II", typ, len(data)) + data + b"\0" * (-len(data) % 8)

    x = np.array([1.5, -2.0, 3.25])
    body = (el(6, struct.pack(">II", 6, 0)) + el(5, struct.pack(">ii", 3, 1)) + el(1, b"x")
            + el(9, x.astype(">f8").tobytes()))
    body_i = (el(6, struct.pack(">II", 6, 0)) + el(5, struct.pack(">ii", 1, 3)) + el(1, b"f")
              + el(3, np.array([7, -8, 9], ">i2").tobytes()))  # a double stored as int16, as MATLAB does
    head = b"MATLAB 5.0 MAT-file, hand-made".ljust(116, b" ") + b"\0" * 8 + struct.pack(">H", 0x0100) + b"MI"
    comp = zlib.compress(el(14, body_i))
    p = tmp_path / "be.mat"
    p.write_bytes(head + el(14, body) + struct.pack(">II", 15, len(comp)) + comp)
    got = read_mat(str(p))
    assert sorted(got) == ["f", "x"]
    np.testing.assert_array_equal(got["x"].array, x.reshape(3, 1))
    np.testing.assert_array_equal(got["f"].array, [[7.0, -8.0, 9.0]])
    sio = pytest.importorskip("scipy.io")
    ref = sio.loadmat(p)
    np.testing.assert_array_equal(got["x"].array, ref["x"])
    np.testing.assert_array_equal(got["f"].array, ref["f"])
    assert os.path.getsize(p) > 128


def test_command_none_and_an_epoch_time_column(tmp_path, capsys):
    """``--command none`` drops a ``command`` column; a time column in ns since the epoch keeps its 1 ns steps."""
    n = 64
    t_ns = 1_700_000_000_123_456_789 + np.arange(n, dtype=np.int64) * 125_000  # 8 kHz
    t_ns[40:] += 125_000 * 3  # 3 samples missing: a gap
    p = tmp_path / "e.npz"
    np.savez(p, t=t_ns, position=np.arange(n) * 1e-9, force=np.ones(n), command=np.zeros(n))
    out = tmp_path / "e.mcap"
    code, stdout, err = _run(["convert", str(p), "--time-column", "t", "--time-scale", "1e-9", "--command", "none", "--out", str(out)], capsys)
    assert code == 0, err
    assert "command none" in stdout and "8000 Hz" in stdout and "1 gap(s)" in stdout
    log = load_log(out)
    assert log.command is None
    ref = (t_ns - t_ns[0]).astype(np.float64) * 1e-9
    np.testing.assert_allclose(log.t, ref, rtol=0, atol=1e-12)  # within 1 ns (the epoch would have cost 256 ns)
    assert [(g["index"], g["missing_samples"]) for g in log.gaps] == [(40, 3)]
    csv = tmp_path / "ros.csv"  # what a ROS bag's CSV export looks like: %time in ns
    csv.write_text("%time,field.position0,field.effort0\n" + "".join(f"{int(v)},{i * 1e-9!r},1.0\n" for i, v in enumerate(t_ns)))
    convert(csv, tmp_path / "r.mcap", position="field.position0", force="field.effort0", time_column="%time", time_scale=1e-9)
    log = load_log(tmp_path / "r.mcap")
    np.testing.assert_allclose(log.t, ref, rtol=0, atol=1e-12)
    assert log.sample_rate_hz == pytest.approx(8000.0, rel=1e-12)


@pytest.mark.slow
@needs_emps
def test_emps_convert_then_identify_matches_the_committed_log(tmp_path, capsys):
    """End to end: the CSV through ``niasa convert`` and ``identify --force-timing sampled`` gives data/emps.mcap's fit."""
    import json

    out = tmp_path / "e.mcap"
    code, _, err = _run(["convert", str(EMPS_DIR / "EMPS_train.csv"), "--position", "qm", "--force", "vir", "--force-scale", repr(GTAU),
                         "--command", "qg", "--time-column", "t", "--rate-hz", "1000", "--encoder-resolution", "auto", "--out", str(out)], capsys)
    assert code == 0, err
    fits = []
    for log, js in ((out, tmp_path / "e.json"), (EMPS_MCAP, tmp_path / "ref.json")):
        code, _, err = _run(["identify", str(log), "--force-timing", "sampled", "--out", str(js), "--no-plot", "--quiet"], capsys)
        assert code == 0, err
        fits.append(json.loads(js.read_text()))
    a, b = ({k: (e["value"], e.get("ci95"), e["identified"]) for k, e in f["parameters"].items()} for f in fits)
    assert a == b and fits[0]["nominal"]["usable"] == fits[1]["nominal"]["usable"]
    a = {k: v[0] for k, v in a.items()}
    assert a["mass"] == pytest.approx(95.1089, rel=1e-2) and a["f_c"] == pytest.approx(20.3935, rel=1e-2)


def test_mat_object_is_listed_and_the_rest_read(tmp_path):
    """An object (mxOPAQUE: a MATLAB table/string/timeseries; name, 'MCOS', class name, data) beside a
    numeric variable, and the nameless subsystem block MATLAB appends: the variable is read, the object named."""
    def el(typ, data: bytes) -> bytes:
        return struct.pack("<II", typ, len(data)) + data + b"\0" * (-len(data) % 8)

    x = np.linspace(0.0, 1.0, 7)
    num = el(14, el(6, struct.pack("<II", 6, 0)) + el(5, struct.pack("<ii", 7, 1)) + el(1, b"x") + el(9, x.tobytes()))
    meta = el(14, el(6, struct.pack("<II", 13, 0)) + el(5, struct.pack("<ii", 6, 1)) + el(1, b"")
              + el(6, np.array([0xDD000000, 2, 1, 1, 1, 1], "<u4").tobytes()))
    obj = el(14, el(6, struct.pack("<II", 17, 0)) + el(1, b"T") + el(1, b"MCOS") + el(1, b"table") + meta)
    sub = el(14, el(6, struct.pack("<II", 9, 0)) + el(5, struct.pack("<ii", 1, 8)) + el(1, b"") + el(2, bytes(8)))
    head = b"MATLAB 5.0 MAT-file, hand-made".ljust(116, b" ") + b"\0" * 8 + struct.pack("<H", 0x0100) + b"IM"
    p = tmp_path / "obj.mat"
    p.write_bytes(head + num + obj + sub)
    got = read_mat(str(p))
    assert sorted(got) == ["T", "x"]
    np.testing.assert_array_equal(got["x"].array.ravel(), x)
    assert got["T"].array is None and got["T"].why == "MATLAB object of class 'table'"
    with pytest.raises(NiasaError, match=r"obj\.mat: variable 'T' holds MATLAB object of class 'table' data"):
        convert(p, tmp_path / "o.mcap", position="x", force="T", rate_hz=100.0)


def test_damaged_inputs_never_traceback(tmp_path, capsys):
    """Seeded mutations of a good CSV, .mat, .npz and .npy (bytes flipped, cut, cells garbled): every
    conversion ends in exit 0 or one error line with exit 2."""
    sio = pytest.importorskip("scipy.io")
    rng = np.random.default_rng(21)
    t_ms, x_mm, f_kn, c_mm = _stage(n=40, seed=6)
    good_csv = "t,x,f,command\n" + "".join(f"{float(a)!r},{float(b)!r},{float(c)!r},{float(d)!r}\n" for a, b, c, d in zip(t_ms, x_mm, f_kn, c_mm))
    m = tmp_path / "good.mat"
    sio.savemat(m, {"t": t_ms, "x": x_mm, "f": f_kn, "s": {"a": x_mm}}, do_compression=bool(rng.integers(2)))
    good_mat = m.read_bytes()
    sio.savemat(m, {"t": t_ms, "x": x_mm, "f": f_kn}, do_compression=False)
    plain_mat = m.read_bytes()
    np.savez(tmp_path / "good.npz", t=t_ms, x=x_mm, f=f_kn)
    good_npz = (tmp_path / "good.npz").read_bytes()
    rec = np.zeros(40, dtype=[("t", "f8"), ("x", "f8"), ("f", "f8")])
    rec["t"], rec["x"], rec["f"] = t_ms, x_mm, f_kn
    np.save(tmp_path / "good.npy", rec)
    good_npy = (tmp_path / "good.npy").read_bytes()
    junk = list(",;\t\n\"'#-.eE nanNaN1x\x00")
    codes = []
    binaries = {1: (good_mat, ".mat"), 2: (plain_mat, ".mat"), 3: (good_npz, ".npz"), 4: (good_npy, ".npy")}
    for trial in range(100):
        if trial % 5 == 0:
            text = list(good_csv)
            for _ in range(int(rng.integers(1, 6))):
                i = int(rng.integers(len(text)))
                op = rng.integers(3)
                if op == 0:
                    text[i] = junk[int(rng.integers(len(junk)))]
                elif op == 1:
                    del text[i]
                else:
                    text.insert(i, junk[int(rng.integers(len(junk)))])
            src = tmp_path / f"m{trial}.csv"
            src.write_text("".join(text))
        else:
            data, suffix = binaries[trial % 5]
            raw = bytearray(data)
            if rng.integers(2):
                raw = raw[: int(rng.integers(100, len(raw)))]
            for _ in range(int(rng.integers(1, 8))):
                raw[int(rng.integers(len(raw)))] = int(rng.integers(256))
            src = tmp_path / f"m{trial}{suffix}"
            src.write_bytes(bytes(raw))
        code, _, err = _run(["convert", str(src), "--position", "x", "--force", "f", "--time-column", "t", "--time-scale", "1e-3",
                             "--out", str(tmp_path / "o.mcap")], capsys)
        assert code in (0, 2), err
        if code == 2:
            assert len(err.strip().splitlines()) == 1 and err.startswith("niasa: error: "), err
        codes.append(code)
    assert 0 in codes and 2 in codes  # both outcomes exercised


@pytest.mark.parametrize("encoding", ["json", "protobuf"])
def test_other_encodings(tmp_path, encoding):
    if encoding == "protobuf":
        pytest.importorskip("google.protobuf")
    t_ms, x_mm, f_kn, c_mm = _stage(n=30, seed=7)
    p = tmp_path / "d.npz"
    np.savez(p, position=x_mm * 1e-3, force=f_kn, command=c_mm * 1e-3)
    convert(p, tmp_path / "d.mcap", rate_hz=1000.0, encoding=encoding, joint="j1")
    log = load_log(tmp_path / "d.mcap", joint="j1")
    np.testing.assert_array_equal(log.position, x_mm * 1e-3)
    np.testing.assert_array_equal(log.force, f_kn)
    np.testing.assert_array_equal(log.command, c_mm * 1e-3)


def test_output_problems_are_one_line(tmp_path, capsys):
    src = _csv(tmp_path, GOOD)
    (tmp_path / "file").write_text("")
    for out, words in ((tmp_path / "file" / "o.mcap", ["--out", "not a directory"]), (src, ["--out", "is the input file"])):
        code, _, err = _run(["convert", str(src), "--position", "x", "--force", "f", "--rate-hz", "1000", "--out", str(out)], capsys)
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert all(w in err for w in words), err
    assert src.read_text() == GOOD
