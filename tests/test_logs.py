"""MCAP stage logs: round trips, encodings, the vectorised reader against mcap_ros2, broken files."""

from __future__ import annotations

import os
import struct

import numpy as np
import pytest

from identification import StageLog, _cdr, load_log, logs, write_log
from niasa_jax.errors import NiasaError

T0 = 1_700_000_000_123_456_789  # an epoch-like start [ns]


def _signals(n: int = 3000, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 1000.0
    x = np.cumsum(rng.normal(scale=1e-6, size=n))
    f = rng.normal(scale=5.0, size=n)
    c = x + rng.normal(scale=1e-7, size=n)
    return t, x, f, c


@pytest.fixture()
def ros2_log(tmp_path):
    t, x, f, c = _signals()
    p = tmp_path / "stage.mcap"
    write_log(p, t, x, f, c, metadata={"stage": {"name": "test", "moving_mass_kg": "1.5"}}, chunk_size=8192, t0_ns=T0)
    return p, (t, x, f, c)


def _raw_log(path, states, commands=(), *, state_topic="/stage/joint_states", command_topic="/stage/joint_commands", finish=True, chunk_size=1 << 20):
    """Write messages exactly as given: states = [(t_ns, encoded bytes)], commands likewise."""
    from mcap.writer import Writer

    f = open(path, "wb")
    w = Writer(f, chunk_size=chunk_size)
    w.start(profile="ros2", library="test")
    sid = w.register_schema(_cdr.JOINT_STATE, "ros2msg", _cdr.JOINT_STATE_MSGDEF.encode())
    sc = w.register_channel(state_topic, "cdr", sid)
    cc = w.register_channel(command_topic, "cdr", sid) if commands else None
    msgs = [(tn, sc, d) for tn, d in states] + [(tn, cc, d) for tn, d in commands]
    msgs.sort(key=lambda m: m[0])  # stable: states before commands at the same time
    for tn, ch, d in msgs:
        w.add_message(ch, tn, d, tn)
    if finish:
        w.finish()
        f.close()
    else:
        f.flush()
        return f, w
    return None


def _state(tn: int, x: float, e: float, **kw) -> tuple[int, bytes]:
    return tn, _cdr.encode_joint_state(tn // 10**9, tn % 10**9, [x], kw.pop("velocity", ()), [e], **kw)


def _reference(path):
    """Decode message by message with mcap_ros2 (independent of our reader)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = {}
    with open(path, "rb") as fh:
        for _s, ch, m, msg in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(log_time_order=False):
            out.setdefault(ch.topic, []).append((m.log_time, msg.position[0], msg.effort[0] if len(msg.effort) else np.nan))
    return {k: np.array(v) for k, v in out.items()}


# ---------------------------------------------------------------------------------------------
# round trips and encodings


def test_round_trip_bit_exact(ros2_log):
    p, (t, x, f, c) = ros2_log
    log = load_log(p)
    assert isinstance(log, StageLog)
    assert log.t.dtype == np.float64 and np.array_equal(log.t, t)
    assert log.t0_ns == T0
    assert np.array_equal(log.position, x) and np.array_equal(log.force, f) and np.array_equal(log.command, c)
    assert log.metadata == {"stage": {"name": "test", "moving_mass_kg": "1.5"}}
    assert log.segments == ((0, len(t)),) and log.gaps == ()
    assert log.sample_rate_hz == pytest.approx(1000.0)
    assert log.recovered is None


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_encodings_read_identically(tmp_path, ros2_log, encoding, compression):
    p, (t, x, f, c) = ros2_log
    ref = load_log(p)
    q = tmp_path / f"{encoding}.mcap"
    write_log(q, t, x, f, c, metadata={"stage": {"name": "test", "moving_mass_kg": "1.5"}}, t0_ns=T0, encoding=encoding, compression=compression)
    other = load_log(q)
    for name in ("t", "position", "force", "command"):
        assert np.array_equal(getattr(other, name), getattr(ref, name)), name
    assert other.t0_ns == ref.t0_ns and other.metadata == ref.metadata


def test_cdr_encoder_byte_identical_to_mcap_ros2():
    from mcap_ros2._dynamic import serialize_dynamic

    enc = serialize_dynamic(_cdr.JOINT_STATE, _cdr.JOINT_STATE_MSGDEF)[_cdr.JOINT_STATE]
    cases = [
        dict(position=[1.25e-3], effort=[-7.5]),
        dict(position=[0.1], effort=[]),
        dict(position=[1.0, 2.0], velocity=[3.0], effort=[4.0], name=["x", "yz"], frame_id="stage"),
        dict(position=[], velocity=[], effort=[], name=["abc"], frame_id=""),
        dict(position=[np.nan], effort=[np.inf]),
    ]
    for kw in cases:
        msg = {"header": {"stamp": {"sec": 1_700_000_000, "nanosec": 123}, "frame_id": kw.get("frame_id", "")},
               "name": kw.get("name", []), "position": kw["position"], "velocity": kw.get("velocity", []), "effort": kw["effort"]}
        ours = _cdr.encode_joint_state(1_700_000_000, 123, kw["position"], kw.get("velocity", ()), kw["effort"],
                                       name=kw.get("name", ()), frame_id=kw.get("frame_id", ""))
        assert ours == enc(msg)
        d = _cdr.decode_joint_state(ours)
        assert d.name == tuple(kw.get("name", ())) and d.frame_id == kw.get("frame_id", "")
        np.testing.assert_array_equal(d.position, kw["position"])
    t_ns = np.array([0, 999_999_999, 1_700_000_000_000_000_001])
    blob, size = _cdr.encode_joint_states_batch(t_ns, np.array([1.0, -2.0, 3.5]), np.array([0.5, 0.25, -1.0]))
    for i, tn in enumerate(t_ns.tolist()):
        msg = {"header": {"stamp": {"sec": tn // 10**9, "nanosec": tn % 10**9}, "frame_id": ""}, "name": [],
               "position": [[1.0, -2.0, 3.5][i]], "velocity": [], "effort": [[0.5, 0.25, -1.0][i]]}
        assert blob[i * size:(i + 1) * size] == enc(msg)


def test_fast_path_equals_mcap_ros2(ros2_log):
    p, _ = ros2_log
    ref = _reference(p)
    log = load_log(p)
    s, cmd = ref["/stage/joint_states"], ref["/stage/joint_commands"]
    assert np.array_equal(log.position, s[:, 1]) and np.array_equal(log.force, s[:, 2]) and np.array_equal(log.command, cmd[:, 1])
    scan = logs._scan(str(p), {"/stage/joint_states": logs._Want("/stage/joint_states", {"position": ("position", 0)})})
    assert scan.fast_messages == 3000 and scan.exact_messages == 0


def test_mixed_layout_chunk_uses_exact_fallback(tmp_path):
    n = 500
    t_ns = T0 + np.arange(n) * 1_000_000
    rng = np.random.default_rng(1)
    x, e = rng.normal(size=n), rng.normal(size=n)
    states = [_state(int(t_ns[i]), x[i], e[i]) for i in range(n)]
    states[10] = _state(int(t_ns[10]), x[10], e[10], name=["axis"])          # different length
    states[20] = _state(int(t_ns[20]), x[20], e[20], velocity=[0.5])         # different length
    states[30] = _state(int(t_ns[30]), x[30], e[30], frame_id="a")           # ok length, other bytes
    p = tmp_path / "mixed.mcap"
    _raw_log(p, states, chunk_size=4096)
    log = load_log(p)
    ref = _reference(p)["/stage/joint_states"]
    assert np.array_equal(log.position, x) and np.array_equal(log.force, e)
    assert np.array_equal(log.position, ref[:, 1]) and np.array_equal(log.force, ref[:, 2])
    scan = logs._scan(str(p), {"/stage/joint_states": logs._Want("/stage/joint_states", {"position": ("position", 0)})})
    assert scan.exact_messages > 0 and scan.fast_messages > 0 and scan.exact_messages + scan.fast_messages == n


def test_mapping_options_and_force_scale(tmp_path):
    t, x, f, c = _signals(200)
    p = tmp_path / "other.mcap"
    write_log(p, t, x, f, c, position_topic="/axis/state", command_topic="/axis/cmd")
    with pytest.raises(NiasaError, match=r"/stage/joint_states not found.*/axis/cmd.*/axis/state"):
        load_log(p)
    log = load_log(p, position_topic="/axis/state", force_topic="/axis/state", command_topic="/axis/cmd", force_per_unit=2.5)
    assert np.array_equal(log.force, f * 2.5) and np.array_equal(log.command, c)
    # position from the command topic's field, force from the state topic (same clock)
    log = load_log(p, position_topic="/axis/cmd", force_topic="/axis/state", command_topic=None)
    assert np.array_equal(log.position, c) and np.array_equal(log.force, f) and log.command is None
    with pytest.raises(NiasaError, match=r"field 'velocity\[0\]'"):
        load_log(p, position_topic="/axis/state", force_topic="/axis/state", force_field="velocity[0]", command_topic=None)


def test_cli_mapping_helper_round_trip():
    import argparse

    ap = argparse.ArgumentParser()
    logs.add_mapping_arguments(ap)
    kw = logs.mapping_from_args(ap.parse_args(["--force-topic", "/f", "--command-topic", "none", "--force-per-unit", "3", "--allow-truncated"]))
    assert kw["force_topic"] == "/f" and kw["command_topic"] is None and kw["force_per_unit"] == 3.0 and kw["allow_truncated"]
    import inspect

    assert set(kw) <= set(inspect.signature(load_log).parameters)


# ---------------------------------------------------------------------------------------------
# broken files


def test_empty_and_not_mcap(tmp_path):
    e = tmp_path / "empty.mcap"
    e.write_bytes(b"")
    with pytest.raises(NiasaError, match="empty"):
        load_log(e)
    j = tmp_path / "junk.mcap"
    j.write_bytes(b"t,qm,qg,vir\n0,0,0,0\n")
    with pytest.raises(NiasaError, match="not an MCAP file"):
        load_log(j)
    with pytest.raises(NiasaError, match="cannot read"):
        load_log(tmp_path / "missing.mcap")


def test_truncated_recovers_complete_chunks_or_errors(ros2_log, tmp_path):
    p, (t, x, f, c) = ros2_log
    data = p.read_bytes()
    for frac in (0.0, 0.003, 0.1, 0.37, 0.5, 0.81, 0.97):
        cut = max(int(len(data) * frac), 3)
        q = tmp_path / f"cut{cut}.mcap"
        q.write_bytes(data[:cut])
        try:
            log = load_log(q, allow_truncated=True)
        except NiasaError as exc:
            assert "truncated" in str(exc) and "0 samples" in str(exc)
            continue
        n = len(log.t)
        assert 0 < n <= len(t)
        # never garbage: a prefix of what was written
        assert np.array_equal(log.position, x[:n]) and np.array_equal(log.force, f[:n]) and np.array_equal(log.t, t[:n])
        if log.recovered is not None:
            assert log.recovered["samples"] == n and log.recovered["t_end_s"] == pytest.approx(t[n - 1])
            with pytest.raises(NiasaError, match=rf"{n} samples recovered.*--allow-truncated"):
                load_log(q)


def test_unfinished_writer_loses_only_partial_chunk(tmp_path):
    n = 2000
    t_ns = T0 + np.arange(n) * 1_000_000
    x = np.arange(n) * 1e-6
    p = tmp_path / "crash.mcap"
    fh, _w = _raw_log(p, [_state(int(t_ns[i]), x[i], 1.0) for i in range(n)], finish=False, chunk_size=4096)
    try:
        with pytest.raises(NiasaError, match=r"truncated or unfinished.*samples recovered.*--allow-truncated"):
            load_log(p)
        log = load_log(p, allow_truncated=True)
    finally:
        fh.close()
    k = len(log.t)
    assert 0 < k < n and np.array_equal(log.position, x[:k])
    assert log.recovered["complete_chunks"] >= 1


def _first_chunk(data: bytes) -> tuple[int, int]:
    """(offset, length) of the first Chunk record."""
    pos = 8
    while True:
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 6:
            return pos, length
        pos += 9 + length


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_flipped_bytes_in_chunk_detected(tmp_path, compression):
    t, x, f, c = _signals(2000)
    p = tmp_path / "ok.mcap"
    write_log(p, t, x, f, c, chunk_size=8192, compression=compression)
    data = bytearray(p.read_bytes())
    off, length = _first_chunk(bytes(data))
    for where in (0.5, 0.8):
        bad = bytearray(data)
        i = off + 9 + int(length * where)
        bad[i] ^= 0x5A
        bad[i + 1] ^= 0xA5
        q = tmp_path / "bad.mcap"
        q.write_bytes(bytes(bad))
        with pytest.raises(NiasaError, match=rf"corrupted log: .*chunk at byte offset {off}"):
            load_log(q)


def test_dropped_messages_are_gaps(tmp_path):
    t, x, f, c = _signals(1000)
    keep = np.ones(1000, bool)
    keep[100:105] = False  # 5 samples dropped
    keep[700] = False      # 1 sample dropped
    p = tmp_path / "gaps.mcap"
    write_log(p, t[keep], x[keep], f[keep], c[keep])
    log = load_log(p)
    assert len(log.t) == keep.sum()
    assert [g["missing_samples"] for g in log.gaps] == [5, 1]
    assert log.gaps[0]["index"] == 100 and log.gaps[0]["time_s"] == pytest.approx(0.105)
    assert log.segments == ((0, 100), (100, 695), (695, 994))
    assert np.array_equal(log.position, x[keep])  # nothing interpolated
    assert log.sample_rate_hz == pytest.approx(1000.0)


def test_duplicate_and_backwards_timestamps(tmp_path):
    t_ns = [T0 + i * 1_000_000 for i in range(50)]
    dup = [_state(tn, 0.0, 0.0) for tn in t_ns]
    dup.insert(21, dup[20])
    p = tmp_path / "dup.mcap"
    _raw_log(p, dup)
    with pytest.raises(NiasaError, match=r"/stage/joint_states: timestamps must strictly increase but 1 repeated \(first at message 21"):
        load_log(p)
    back = [_state(tn, 0.0, 0.0) for tn in t_ns]
    back[30], back[31] = back[31], back[30]
    q = tmp_path / "back.mcap"
    from mcap.writer import (
        Writer,  # write in the given (wrong) order, bypassing sorting
    )

    with open(q, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema(_cdr.JOINT_STATE, "ros2msg", _cdr.JOINT_STATE_MSGDEF.encode())
        ch = w.register_channel("/stage/joint_states", "cdr", sid)
        for tn, d in back:
            w.add_message(ch, tn, d, tn)
        w.finish()
    with pytest.raises(NiasaError, match="going backwards"):
        load_log(q)


def test_nan_and_inf_values(tmp_path):
    t, x, f, c = _signals(300)
    f = f.copy()
    f[[40, 41, 200]] = [np.nan, np.inf, np.nan]
    p = tmp_path / "nan.mcap"
    write_log(p, t, x, f, c)
    with pytest.raises(NiasaError, match=r"field effort\[0\]: 3 non-finite value\(s\).*first at sample 40 \(t = 0.040000 s"):
        load_log(p)


def test_different_clocks(tmp_path):
    t_ns = [T0 + i * 1_000_000 for i in range(100)]
    states = [_state(tn, 0.0, 1.0) for tn in t_ns]
    # commands stamped by another clock: half a period late
    cmds = [(tn + 500_000, _cdr.encode_joint_state(0, 0, [0.0])) for tn in t_ns]
    p = tmp_path / "clock.mcap"
    _raw_log(p, states, cmds)
    with pytest.raises(NiasaError, match=r"different clocks: 99 of 100 /stage/joint_commands timestamps"):
        load_log(p)
    # force on its own topic, stamped by a clock 1000 s off
    fstates = [(tn + 10**12, _cdr.encode_joint_state(0, 0, (), (), [1.0])) for tn in t_ns]
    q = tmp_path / "clock2.mcap"
    _raw_log(q, states, fstates, command_topic="/force")
    with pytest.raises(NiasaError, match="different clocks"):
        load_log(q, force_topic="/force", command_topic=None)


def test_commands_on_the_same_clock_are_held(tmp_path):
    t_ns = [T0 + i * 1_000_000 for i in range(10)]
    states = [_state(tn, i * 1.0, 0.0) for i, tn in enumerate(t_ns)]
    cmds = [(t_ns[i], _cdr.encode_joint_state(0, 0, [float(i)])) for i in (0, 3, 7)]
    p = tmp_path / "hold.mcap"
    _raw_log(p, states, cmds)
    log = load_log(p)
    assert log.command.tolist() == [0, 0, 0, 3, 3, 3, 3, 7, 7, 7]


def test_missing_topic_lists_topics(ros2_log):
    p, _ = ros2_log
    with pytest.raises(NiasaError, match=r"topic /stage/joint_state not found; topics in the file: /stage/joint_commands \(3000 messages\), /stage/joint_states \(3000 messages\)"):
        load_log(p, position_topic="/stage/joint_state")


def test_undecodable_encoding(tmp_path):
    from mcap.writer import Writer

    p = tmp_path / "msgpack.mcap"
    with open(p, "wb") as fh:
        w = Writer(fh)
        w.start()
        ch = w.register_channel("/stage/joint_states", "msgpack", 0)
        for i in range(3):
            w.add_message(ch, i, b"\x81\xa1x\x00", i)
        w.finish()
    with pytest.raises(NiasaError, match="cannot decode message encoding 'msgpack'"):
        load_log(p)


# ---------------------------------------------------------------------------------------------
# CLI


def test_cli_inspect_ok_and_broken(ros2_log, tmp_path, capsys):
    from niasa_jax.cli import main

    p, _ = ros2_log
    assert main(["inspect", str(p), "--json"]) == 0
    import json

    out = json.loads(capsys.readouterr().out)
    assert out["samples"] == 3000 and out["topics"]["/stage/joint_states"]["messages"] == 3000
    assert out["sample_rate_hz"] == pytest.approx(1000.0)
    assert main(["inspect", str(p)]) == 0
    capsys.readouterr()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(p.read_bytes()[: os.path.getsize(p) // 2])
    assert main(["inspect", str(cut)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("niasa: error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert "--allow-truncated" in err
    assert main(["inspect", str(cut), "--allow-truncated"]) == 0
    capsys.readouterr()
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello world, not a log")
    assert main(["inspect", str(junk)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not an MCAP file" in err


def test_reversals_ignore_quantisation():
    q = 5e-8
    t = np.linspace(0, 3, 3001)
    x = np.round(1e-3 * np.sin(2 * np.pi * t) / q) * q
    x[1000:1010] += np.array([1, 0, 1, 0, 1, 0, 1, 0, 1, 0]) * q  # one-count chatter
    n, _ = logs.count_reversals(x, 3 * q)
    assert n == 6
    assert logs.encoder_quantum(x) == pytest.approx(q)


def test_cli_log_writes_a_readable_log(tmp_path, capsys):
    from niasa_jax.cli import main

    out = tmp_path / "sim.mcap"
    assert main(["log", "--out", str(out), "--moves", "1", "--seed", "3", "--force-noise", "0.01"]) == 0
    log = load_log(out)
    assert log.command is not None and len(log.t) > 100 and log.gaps == ()
    assert "truth" in log.metadata and "stage" in log.metadata
    assert log.metadata["truth"]["sigma_N_per_m"] == "8000000.0"
    before = out.read_bytes()
    assert main(["log", "--out", str(out), "--moves", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--moves" in err[0]
    assert out.read_bytes() == before  # a refused run leaves the existing file alone


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_fuzz_flips_and_cuts_never_give_garbage(tmp_path, compression):
    """Random single-byte flips and cuts anywhere: a NiasaError, or exactly (a prefix of) the data."""
    t, x, f, c = _signals(200, seed=5)
    p = tmp_path / "ok.mcap"
    write_log(p, t, x, f, c, chunk_size=2048, compression=compression, metadata={"stage": {"name": "fuzz"}})
    data = p.read_bytes()
    rng = np.random.default_rng(7)
    q = tmp_path / "bad.mcap"
    cases = [("flip", int(i)) for i in rng.integers(0, len(data), 120)] + [("cut", int(i)) for i in rng.integers(1, len(data), 60)]
    outcomes = {"error": 0, "prefix": 0}
    for kind, i in cases:
        b = bytearray(data)
        if kind == "flip":
            b[i] ^= 0xFF
        else:
            del b[i:]
        q.write_bytes(bytes(b))
        try:
            log = load_log(q, allow_truncated=True)
        except NiasaError:
            outcomes["error"] += 1
            continue
        k = len(log.t)
        assert 0 < k <= len(t), (kind, i)
        for got, want in ((log.t, t), (log.position, x), (log.force, f), (log.command, c)):
            assert np.array_equal(got, want[:k]), (kind, i)
        outcomes["prefix"] += 1
    assert outcomes["error"] > 0 and outcomes["prefix"] > 0


def test_protobuf_optional(tmp_path, monkeypatch):
    t, x, f, c = _signals(50)
    p = tmp_path / "pb.mcap"
    write_log(p, t, x, f, c, encoding="protobuf")
    monkeypatch.setitem(__import__("sys").modules, "google.protobuf", None)
    with pytest.raises(NiasaError, match="needs the 'protobuf'"):
        load_log(p)
    with pytest.raises(NiasaError, match="needs the 'protobuf'"):
        write_log(tmp_path / "pb2.mcap", t, x, f, c, encoding="protobuf")


def _big_endian(le: bytes) -> bytes:
    """Byte-swap the standard single-joint layout (sec, nanosec, counts, float64s) to CDR_BE."""
    b = bytearray(le)
    b[1] = 0
    for off in (4, 8, 12, 20, 24, 36, 40):
        b[off:off + 4] = b[off:off + 4][::-1]
    for off in (28, 44):
        b[off:off + 8] = b[off:off + 8][::-1]
    return bytes(b)


def test_big_endian_cdr_fast_and_exact(tmp_path):
    n = 300
    rng = np.random.default_rng(2)
    x, e = rng.normal(size=n), rng.normal(size=n)
    t_ns = [T0 + i * 1_000_000 for i in range(n)]
    states = [(tn, _big_endian(_state(tn, x[i], e[i])[1])) for i, tn in enumerate(t_ns)]
    p = tmp_path / "be.mcap"
    _raw_log(p, states)
    ref = _reference(p)["/stage/joint_states"]
    assert np.array_equal(ref[:, 1], x)  # mcap_ros2 agrees that the bytes are valid CDR_BE
    log = load_log(p)
    assert np.array_equal(log.position, x) and np.array_equal(log.force, e)
    d = _cdr.decode_joint_state(states[0][1])
    assert not d.little_endian and d.position == (x[0],) and d.sec == T0 // 10**9


def test_separate_force_topic_with_drops(tmp_path):
    """Force on its own topic, same clock; a sample dropped on either topic is a gap, not an error."""
    n = 100
    t_ns = [T0 + i * 1_000_000 for i in range(n)]
    x = np.arange(n) * 1e-6
    fv = np.arange(n) * 0.5
    states = [(tn, _cdr.encode_joint_state(0, 0, [x[i]])) for i, tn in enumerate(t_ns) if i != 40]
    forces = [(tn, _cdr.encode_joint_state(0, 0, (), (), [fv[i]])) for i, tn in enumerate(t_ns) if i != 70]
    p = tmp_path / "sep.mcap"
    _raw_log(p, states, forces, command_topic="/force")
    log = load_log(p, force_topic="/force", position_field="position[0]", command_topic=None)
    keep = np.ones(n, bool)
    keep[[40, 70]] = False
    assert np.array_equal(log.position, x[keep]) and np.array_equal(log.force, fv[keep])
    assert [g["index"] for g in log.gaps] == [40, 69] and len(log.segments) == 3


def test_unchunked_and_unindexed_files(tmp_path):
    """Messages outside chunks, and chunks without message indexes, read the same."""
    from mcap.writer import IndexType, Writer

    n = 120
    t_ns = [T0 + i * 1_000_000 for i in range(n)]
    x = np.arange(n) * 1e-6
    for kw in (dict(use_chunking=False), dict(index_types=IndexType.NONE, chunk_size=1024)):
        p = tmp_path / "plain.mcap"
        with open(p, "wb") as fh:
            w = Writer(fh, **kw)
            w.start()
            sid = w.register_schema(_cdr.JOINT_STATE, "ros2msg", _cdr.JOINT_STATE_MSGDEF.encode())
            ch = w.register_channel("/stage/joint_states", "cdr", sid)
            for i, tn in enumerate(t_ns):
                w.add_message(ch, tn, _state(tn, x[i], 2.0)[1], tn)
            w.finish()
        log = load_log(p)
        assert np.array_equal(log.position, x) and np.all(log.force == 2.0) and log.command is None


def test_other_ros2_schema_with_field_path(tmp_path):
    """A non-JointState ros2msg log (a current, not a force) mapped with topic/field options."""
    from mcap_ros2.writer import Writer as Ros2Writer

    msgdef = "float64 pos\nfloat64[] current\n"
    p = tmp_path / "amps.mcap"
    n = 50
    with open(p, "wb") as fh:
        w = Ros2Writer(fh)
        schema = w.register_msgdef("acme/msg/Axis", msgdef)
        for i in range(n):
            w.write_message("/axis", schema, {"pos": i * 1e-6, "current": [0.1 * i, 9.0]}, log_time=T0 + i * 10**6)
        w.finish()
    log = load_log(p, position_topic="/axis", position_field="pos", force_topic="/axis", force_field="current[0]",
                   command_topic=None, force_per_unit=12.0)
    assert np.allclose(log.position, np.arange(n) * 1e-6, rtol=0, atol=0)
    assert np.array_equal(log.force, np.array([0.1 * i for i in range(n)]) * 12.0)
    with pytest.raises(NiasaError, match=r"field 'current\[5\]' is missing"):
        load_log(p, position_topic="/axis", position_field="pos", force_topic="/axis", force_field="current[5]", command_topic=None)
