"""MCAP stage logs: round trips, encodings, the vectorised reader against mcap_ros2, broken files."""

from __future__ import annotations

import os
import re
import struct
import zlib

import numpy as np
import pytest

from identification import StageLog, load_log, write_log
from identification.mcap import CHUNK_FLOOR_BYTES, CHUNK_MAX_RATIO, chunk_bound, count_reversals, encoder_quantum
from identification.mcap import cdr as _cdr
from identification.mcap.fields import Joint
from identification.mcap.records import Want
from identification.mcap.scan import scan_file
from niasa_jax.cli.log_options import add_mapping_arguments, mapping_from_args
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


def test_streamed_read_fills_arrays_in_place_and_equals_the_reference(ros2_log, monkeypatch):
    """The chunks are decoded straight into arrays sized by the summary's message counts (no
    per-chunk lists joined afterwards) and the file's pages handed back as they are read: the
    counts are those mcap's own reader finds in the summary; a count too small (the arrays grow),
    too large (they shrink; an absurd one is clamped to what the chunks could hold) or missing gives the same arrays, bit for bit, as mcap_ros2's
    message-by-message decode, with the pages handed back every 4 KiB."""
    import mmap

    from mcap.reader import make_reader

    from identification.mcap import scan as S

    p, (t, x, f, c) = ros2_log
    with open(p, "rb") as fh:
        summary = make_reader(fh).get_summary()
        truth = {summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()}
    with open(p, "rb") as fh:
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        assert S.expected_counts(memoryview(mm), os.path.getsize(p)) == truth == {"/stage/joint_states": 3000, "/stage/joint_commands": 3000}
        mm.close()
    ref = _reference(p)
    s, cmd = ref["/stage/joint_states"], ref["/stage/joint_commands"]
    monkeypatch.setattr(S, "RELEASE_BYTES", 4096)  # the chunks are 8 KiB: pages handed back after each
    logs = []
    # ... and a corrupted count far beyond what the file's chunks could hold is clamped, not allocated
    for counts in (truth, {k: 7 for k in truth}, {k: 10 * v for k, v in truth.items()}, {}, {k: 1 << 62 for k in truth}):
        monkeypatch.setattr(S, "expected_counts", lambda view, size, counts=counts: dict(counts))
        log = load_log(p)
        assert np.array_equal(log.position, s[:, 1]) and np.array_equal(log.force, s[:, 2]) and np.array_equal(log.command, cmd[:, 1])
        assert np.array_equal(log.t, t) and log.position.size == log.force.size == 3000  # as written
        logs.append(log)
    for log in logs[1:]:
        for name in ("t", "position", "force", "command"):
            assert getattr(log, name).tobytes() == getattr(logs[0], name).tobytes()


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
    assert log.recovered is None and log.unfinished is None and log.warnings == ()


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
    scan = scan_file(str(p), {"/stage/joint_states": Want("/stage/joint_states", {"position": ("position", 0)})})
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
    scan = scan_file(str(p), {"/stage/joint_states": Want("/stage/joint_states", {"position": ("position", 0)})})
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
    add_mapping_arguments(ap)
    kw = mapping_from_args(ap.parse_args(["--force-topic", "/f", "--command-topic", "none", "--force-per-unit", "3", "--allow-truncated"]))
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


def _complete_samples_by_the_mcap_library(b: bytes) -> int:
    """Reference for a cut file: the samples (a state and its command at the same time, in order)
    whose records the mcap library's own stream reader reads whole before the cut."""
    import io

    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    topics, seen = {}, {"/stage/joint_states": set(), "/stage/joint_commands": set()}
    try:
        for rec in StreamReader(io.BytesIO(b)).records:
            if isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                seen[topics[rec.channel_id]].add(rec.log_time)
    except Exception:  # noqa: BLE001 - the cut: the reader stops at the first incomplete record
        pass
    n = 0
    for t_ns in sorted(seen["/stage/joint_states"]):
        if t_ns not in seen["/stage/joint_commands"]:
            break
        n += 1
    return n


def test_truncated_recovers_complete_chunks_or_errors(ros2_log, tmp_path):
    """Cuts of a 3000-sample log in 8 KiB chunks: exactly the samples of the chunks the mcap library
    reads whole are recovered, and a cut before the first complete chunk is refused (measured: 2 of
    the 7 cuts refused, 5 recovered with 281, 1136, 1516, 2514 and 3000 samples)."""
    p, (t, x, f, c) = ros2_log
    data = p.read_bytes()
    recovered, refused = [], 0
    for frac in (0.0, 0.003, 0.1, 0.37, 0.5, 0.81, 0.97):
        cut = max(int(len(data) * frac), 3)
        q = tmp_path / f"cut{cut}.mcap"
        q.write_bytes(data[:cut])
        want = _complete_samples_by_the_mcap_library(data[:cut])
        try:
            log = load_log(q, allow_truncated=True)
        except NiasaError as exc:
            assert "truncated" in str(exc) and "0 samples" in str(exc)
            assert want == 0, (cut, want)
            refused += 1
            continue
        n = len(log.t)
        assert n == want, (cut, n, want)
        recovered.append(n)
        # never garbage: a prefix of what was written
        assert np.array_equal(log.position, x[:n]) and np.array_equal(log.force, f[:n]) and np.array_equal(log.t, t[:n])
        if log.recovered is not None:
            assert log.recovered["samples"] == n and log.recovered["t_end_s"] == pytest.approx(t[n - 1])
            with pytest.raises(NiasaError, match=rf"{n} samples recovered.*--allow-truncated"):
                load_log(q)
    assert refused == 2 and len(recovered) == 5 and recovered[-1] == len(t), (refused, recovered)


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
    n, _ = count_reversals(x, 3 * q)
    assert n == 6
    assert encoder_quantum(x) == pytest.approx(q)


def test_cli_log_writes_a_readable_log(tmp_path, capsys):
    from niasa_jax.cli import main

    out = tmp_path / "sim.mcap"
    assert main(["log", "--out", str(out), "--moves", "1", "--seed", "3", "--force-noise", "0.01", "--joint", "y"]) == 0
    with pytest.raises(NiasaError, match="which names 'y'"):
        load_log(out, joint="x")
    log = load_log(out, joint="y")
    assert log.command is not None and len(log.t) > 100 and log.gaps == ()
    assert "truth" in log.metadata and "stage" in log.metadata
    assert log.metadata["truth"]["sigma_N_per_m"] == "8000000.0"
    before = out.read_bytes()
    assert main(["log", "--out", str(out), "--moves", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--moves" in err[0]
    assert out.read_bytes() == before  # a refused run leaves the existing file alone


# Outcomes of the seeded fuzz cases, measured: (kind, "error" | "prefix" | "full") -> count.  A cut
# recovers exactly the complete samples the mcap library reads (checked case by case); a flip is
# refused (CRC, record lengths, CDR checks), or, in a later chunk, the chunks before it are kept, or,
# in bytes the samples do not depend on (e.g. the summary section), the whole data comes back.
# Uncompressed, the file's bytes are the writer's alone: its counts are asserted exactly; zstd's and
# lz4's bytes depend on the compressor's version, so there the counts are held to a margin.
FUZZ_OUTCOMES = {
    "zstd": {("cut", "error"): 2, ("cut", "full"): 11, ("cut", "prefix"): 47,
             ("flip", "error"): 101, ("flip", "full"): 16, ("flip", "prefix"): 3},
    "lz4": {("cut", "error"): 2, ("cut", "full"): 9, ("cut", "prefix"): 49,
            ("flip", "error"): 104, ("flip", "full"): 12, ("flip", "prefix"): 4},
    "none": {("cut", "error"): 2, ("cut", "full"): 7, ("cut", "prefix"): 51,
             ("flip", "error"): 111, ("flip", "full"): 8, ("flip", "prefix"): 1},
}


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_fuzz_flips_and_cuts_never_give_garbage(tmp_path, compression):
    """Random single-byte flips and cuts anywhere: a NiasaError, or exactly (a prefix of) the data;
    a cut exactly the samples the mcap library reads whole; the counts of each outcome as measured."""
    t, x, f, c = _signals(200, seed=5)
    p = tmp_path / "ok.mcap"
    write_log(p, t, x, f, c, chunk_size=2048, compression=compression, metadata={"stage": {"name": "fuzz"}})
    data = p.read_bytes()
    rng = np.random.default_rng(7)
    q = tmp_path / "bad.mcap"
    cases = [("flip", int(i)) for i in rng.integers(0, len(data), 120)] + [("cut", int(i)) for i in rng.integers(1, len(data), 60)]
    outcomes = {}
    for kind, i in cases:
        b = bytearray(data)
        if kind == "flip":
            b[i] ^= 0xFF
        else:
            del b[i:]
        q.write_bytes(bytes(b))
        try:
            log = load_log(q, allow_truncated=True)
            k = len(log.t)
        except NiasaError:
            k = 0
        if kind == "cut":
            assert k == _complete_samples_by_the_mcap_library(bytes(b)), (i, k)
        outcome = "error" if k == 0 else "full" if k == len(t) else "prefix"
        outcomes[(kind, outcome)] = outcomes.get((kind, outcome), 0) + 1
        if k:
            assert 0 < k <= len(t), (kind, i)
            for got, want in ((log.t, t), (log.position, x), (log.force, f), (log.command, c)):
                assert np.array_equal(got, want[:k]), (kind, i)
    measured = FUZZ_OUTCOMES[compression]
    if compression == "none":
        assert outcomes == measured, outcomes
    else:  # another compressor version: other bytes, other cases; flips refused 84-87 % measured
        assert sum(v for (kind, _), v in outcomes.items() if kind == "cut") == 60
        assert outcomes.get(("flip", "error"), 0) >= 0.75 * 120 and outcomes.get(("cut", "prefix"), 0) >= 40, outcomes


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
        assert log.warnings == () and log.unfinished is None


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


# ---------------------------------------------------------------------------------------------
# unfinished files: the data section whole, the summary / footer / closing magic missing (issue 14.3)

MAGIC = b"\x89MCAP0\r\n"


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of every top-level record, walked with struct from the MCAP spec."""
    out, pos = [], 8
    while pos + 9 <= len(data) - 8:
        op, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, op, length))
        pos += 9 + length
    return out


def _layout(data: bytes) -> dict:
    recs = _records(data)
    de = next(p for p, op, _ in recs if op == 0x0F)
    chunks = [(p, n) for p, op, n in recs if op == 6]
    footer = next(p for p, op, _ in recs if op == 2)
    return {"data_end": de, "summary": de + 9 + 4, "footer": footer, "last_chunk": chunks[-1], "records": recs}


@pytest.fixture()
def finished(tmp_path):
    t, x, f, c = _signals(3000)
    p = tmp_path / "finished.mcap"
    write_log(p, t, x, f, c, metadata={"stage": {"name": "cut"}}, chunk_size=8192)
    return p.read_bytes(), (t, x, f, c)


def _cut_at(data: bytes, where: str) -> int:
    lay = _layout(data)
    return {
        "inside the summary": (lay["summary"] + lay["footer"]) // 2,
        "right after DataEnd": lay["summary"],
        "at the footer": lay["footer"],
        "inside the footer header": lay["footer"] + 4,
        "inside the footer": lay["footer"] + 20,
        "inside the closing magic": len(data) - 3,
        "before the closing magic": len(data) - 8,
    }[where]


@pytest.mark.parametrize("where,missing", [
    ("inside the summary", ["summary section", "footer", "closing magic"]),
    ("right after DataEnd", ["summary section", "footer", "closing magic"]),
    ("at the footer", ["footer", "closing magic"]),
    ("inside the footer header", ["footer", "closing magic"]),
    ("inside the footer", ["footer", "closing magic"]),
    ("inside the closing magic", ["closing magic"]),
    ("before the closing magic", ["closing magic"]),
])
def test_unfinished_after_data_end_loads_and_is_named(tmp_path, finished, where, missing):
    """DataEnd complete, the rest cut: every sample loads (no --allow-truncated), the log says so."""
    data, (t, x, f, c) = finished
    q = tmp_path / "cut.mcap"
    q.write_bytes(data[: _cut_at(data, where)])
    log = load_log(q)
    for got, want in ((log.t, t), (log.position, x), (log.force, f), (log.command, c)):
        assert np.array_equal(got, want)
    assert log.recovered is None and log.metadata == {"stage": {"name": "cut"}}
    assert log.unfinished["missing"] == missing and log.unfinished["file_size"] == q.stat().st_size
    assert len(log.warnings) == 1 and log.warnings[0].startswith("unfinished log: ")
    assert "the data section is complete" in log.warnings[0] and "\n" not in log.warnings[0]
    for part in missing:
        assert part in log.warnings[0]


def test_finished_file_has_no_warning(finished, tmp_path):
    data, _ = finished
    p = tmp_path / "ok.mcap"
    p.write_bytes(data)
    log = load_log(p)
    assert log.unfinished is None and log.warnings == () and log.recovered is None


def test_finished_file_without_summary(tmp_path):
    """A summary is optional: a file that ends DataEnd, Footer (summary_start 0), magic is finished;
    the same file cut inside its footer is not."""
    from mcap.writer import IndexType, Writer

    p = tmp_path / "nosummary.mcap"
    with open(p, "wb") as fh:
        w = Writer(fh, index_types=IndexType.NONE, repeat_channels=False, repeat_schemas=False,
                   use_statistics=False, use_summary_offsets=False)
        w.start()
        ch = w.register_channel("/stage/joint_states", "cdr", w.register_schema(_cdr.JOINT_STATE, "ros2msg", _cdr.JOINT_STATE_MSGDEF.encode()))
        for i in range(100):
            w.add_message(ch, T0 + i * 10**6, _state(T0 + i * 10**6, i * 1e-6, 1.0)[1], T0 + i * 10**6)
        w.finish()
    data = p.read_bytes()
    assert _layout(data)["footer"] == _layout(data)["summary"]  # nothing between DataEnd and Footer
    log = load_log(p)
    assert log.warnings == () and log.unfinished is None and len(log.t) == 100
    p.write_bytes(data[:-12])
    assert load_log(p).unfinished["missing"] == ["footer", "closing magic"]


def test_unfinished_before_data_end_and_inside_a_chunk(tmp_path, finished):
    """Cut before DataEnd or inside a chunk: an error naming --allow-truncated; with it, the complete
    chunks (all of them when only DataEnd is missing) and an "unfinished log" warning."""
    data, (t, x, f, c) = finished
    lay = _layout(data)
    off, length = lay["last_chunk"]
    for cut, complete in ((lay["data_end"], True), (off + 9 + length // 2, False)):
        q = tmp_path / f"cut{cut}.mcap"
        q.write_bytes(data[:cut])
        with pytest.raises(NiasaError, match=r"truncated or unfinished log.*--allow-truncated"):
            load_log(q)
        log = load_log(q, allow_truncated=True)
        n = len(log.t)
        assert n == len(t) if complete else 0 < n < len(t)
        assert np.array_equal(log.position, x[:n]) and np.array_equal(log.command, c[:n])
        assert log.unfinished["missing"][:2] == ["data section end", "DataEnd"] and "footer" in log.unfinished["missing"]
        assert log.warnings[0].startswith(f"unfinished log: the file ends inside the data section, at byte {cut} ")
        assert f"{n} samples recovered" in log.warnings[0]


def test_footer_pointing_at_a_removed_summary(tmp_path, finished):
    """Summary cut out, footer kept: loads, names the missing summary section."""
    data, (t, x, f, c) = finished
    lay = _layout(data)
    q = tmp_path / "nosummary.mcap"
    q.write_bytes(data[: lay["summary"]] + data[lay["footer"]:])
    log = load_log(q)
    assert np.array_equal(log.position, x)
    assert log.unfinished["missing"] == ["summary section"] and "there is none" in log.warnings[0]


def test_damaged_summary_warns_but_loads(tmp_path, finished):
    """A flipped byte inside a summary record: the summary CRC catches it; the data still load."""
    data, (t, x, f, c) = finished
    lay = _layout(data)
    pos = next(p for p, op, _ in lay["records"] if op == 0x0B)  # Statistics: counts only
    bad = bytearray(data)
    bad[pos + 9 + 2] ^= 0xFF
    q = tmp_path / "badsummary.mcap"
    q.write_bytes(bytes(bad))
    log = load_log(q)
    assert np.array_equal(log.position, x) and log.unfinished is None
    assert len(log.warnings) == 1 and log.warnings[0].startswith("damaged log end: the summary section") and "CRC" in log.warnings[0]


def test_data_section_crc_written_and_checked(tmp_path, finished):
    """The writer sets DataEnd's data-section CRC (mcap's own StreamReader verifies it); a flipped
    byte outside every chunk (a metadata value, which no chunk CRC covers) is then an error, and
    goes unseen when the CRC is not set (0)."""
    from mcap.records import DataEnd
    from mcap.stream_reader import StreamReader

    data, _ = finished
    p = tmp_path / "ok.mcap"
    p.write_bytes(data)
    with open(p, "rb") as fh:
        ends = [r for r in StreamReader(fh, validate_crcs=True).records if isinstance(r, DataEnd)]
    assert len(ends) == 1 and ends[0].data_section_crc == zlib.crc32(data[: _layout(data)["data_end"]])

    lay = _layout(data)
    meta = next(p for p, op, _ in lay["records"] if op == 0x0C)
    i = data.index(b"cut", meta)  # the value of stage.name
    bad = bytearray(data)
    bad[i] = ord("C")
    q = tmp_path / "bad.mcap"
    q.write_bytes(bytes(bad))
    for cut in (len(bad), (lay["summary"] + lay["footer"]) // 2):  # CRC checked ahead (footer) and in line
        q.write_bytes(bytes(bad[:cut]))
        with pytest.raises(NiasaError, match=r"corrupted log: the data section \(bytes 0\.\.\d+\) fails the CRC stored in its DataEnd"):
            load_log(q)
    de = lay["data_end"]
    bad[de + 9 : de + 13] = b"\0\0\0\0"  # CRC not set: not checked
    q.write_bytes(bytes(bad))
    assert load_log(q).metadata == {"stage": {"name": "Cut"}}


def test_cli_inspect_names_unfinished_log(tmp_path, finished, capsys):
    import json

    from niasa_jax.cli import main

    data, _ = finished
    q = tmp_path / "cut.mcap"
    q.write_bytes(data[: _cut_at(data, "inside the summary")])
    assert main(["inspect", str(q)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[1].startswith("warning: unfinished log: the file is cut inside the summary section")
    assert main(["inspect", str(q), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["unfinished"]["missing"] == ["summary section", "footer", "closing magic"]
    assert doc["warnings"][0].startswith("unfinished log: ") and doc["samples"] == 3000
    p = tmp_path / "ok.mcap"
    p.write_bytes(data)
    assert main(["inspect", str(p), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["unfinished"] is None and doc["warnings"] == []


@pytest.mark.slow
def test_cli_identify_names_unfinished_log(tmp_path, capsys):
    """``niasa identify`` on a simulated log cut inside its summary: fits, and says "unfinished log"."""
    from niasa_jax.cli import main

    p = tmp_path / "sim.mcap"
    assert main(["log", "--out", str(p), "--moves", "1", "--seed", "1"]) == 0
    data = p.read_bytes()
    q = tmp_path / "cut.mcap"
    q.write_bytes(data[: _cut_at(data, "inside the footer")])
    capsys.readouterr()
    assert main(["identify", str(q), "--out", str(tmp_path / "n.json"), "--no-plot", "--quiet",
                 "--starts", "1", "--max-iter", "2", "--adam-steps", "2"]) == 0
    err = capsys.readouterr().err
    assert f"warning: {q}: unfinished log: the file is cut inside the footer" in err


# ---------------------------------------------------------------------------------------------
# hostile chunks: bounded memory (issue 14.4)


def _zstd_rle_frame(total: int, *, content_size: bool = True, fill: bytes = b"\x05", prefix: bytes = b"") -> bytes:
    """A zstd frame of ``total`` bytes built by hand from RFC 8878: ``prefix`` in a raw block, then
    ``fill`` in RLE blocks of 128 KiB (4 bytes each), so 4 GiB take 131 KB; the header declares the
    content size or not."""
    block = 1 << 17
    out = bytearray(struct.pack("<I", 0xFD2FB528))
    out += bytes([(3 << 6) if content_size else 0, 7 << 3])  # FCS 8 bytes / none; window 128 KiB
    if content_size:
        out += struct.pack("<Q", total)
    rest = total - len(prefix)
    sizes = [block] * (rest // block) + ([rest % block] if rest % block else [])
    if prefix:
        out += (int(not sizes) | (0 << 1) | (len(prefix) << 3)).to_bytes(3, "little") + prefix  # raw block
    for i, n in enumerate(sizes):
        out += (int(i == len(sizes) - 1) | (1 << 1) | (n << 3)).to_bytes(3, "little") + fill  # last, RLE, size
    return bytes(out)


def _mstr(x: str) -> bytes:
    """An MCAP string: uint32 length, bytes."""
    return struct.pack("<I", len(x)) + x.encode()


def _rec(op: int, body: bytes) -> bytes:
    """An MCAP record: opcode, uint64 length, body."""
    return struct.pack("<BQ", op, len(body)) + body


def _chunk(declared: int, compression: str, payload: bytes) -> bytes:
    """A Chunk record (CRC 0) declaring ``declared`` uncompressed bytes."""
    return _rec(6, struct.pack("<QQQI", T0, T0 + 10**9, declared, 0) + _mstr(compression) + struct.pack("<Q", len(payload)) + payload)


def _file(*records: bytes) -> bytes:
    """MAGIC, Header, the records, DataEnd, Footer (no summary), MAGIC."""
    return MAGIC + _rec(1, _mstr("ros2") + _mstr("hostile")) + b"".join(records) + _rec(0x0F, b"\0" * 4) + _rec(2, b"\0" * 20) + MAGIC


def _one_chunk_file(path, compression: str, declared: int, payload: bytes) -> None:
    path.write_bytes(_file(_chunk(declared, compression, payload)))


def test_zstd_rle_frame_is_valid_zstd():
    import zstandard

    for cs in (True, False):
        frame = _zstd_rle_frame(300_001, content_size=cs)
        assert zstandard.ZstdDecompressor().decompressobj().decompress(frame) == b"\x05" * 300_001
    frame = _zstd_rle_frame(300_001, prefix=b"head", fill=b"\0")
    assert zstandard.ZstdDecompressor().decompressobj().decompress(frame) == b"head" + bytes(300_001 - 4)
    assert zstandard.frame_content_size(_zstd_rle_frame(4 << 30)) == 4 << 30
    assert len(_zstd_rle_frame(4 << 30)) < 132_000


_RSS_PROBE = r"""
import json, resource, sys
from identification import load_log
from niasa_jax.errors import NiasaError
if sys.platform.startswith("linux"):  # a structural guard as well: no allocation of gigabytes can succeed
    vm = int(open("/proc/self/statm").read().split()[0]) * resource.getpagesize()
    resource.setrlimit(resource.RLIMIT_AS, (vm + (1 << 30), resource.RLIM_INFINITY))
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
try:
    load_log(sys.argv[1])
    msg = None
except NiasaError as exc:
    msg = str(exc)
except MemoryError:
    msg = "MemoryError"
grew = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
print(json.dumps({"error": msg, "rss_growth_kib": grew}))
"""


def _load_in_subprocess(path) -> dict:
    import json
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", _RSS_PROBE, str(path)], capture_output=True, text=True, cwd=root, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("case", ["declares 4 GiB", "declares 1 MiB, header says 4 GiB", "declares 1 MiB, no content size"])
def test_inflating_zstd_chunk_refused_with_bounded_memory(tmp_path, case):
    """A 131 KB file whose zstd chunk inflates to 4 GiB (the issue's 8.5 GB RSS): one line, and the
    loader's peak RSS grows by less than 64 MiB (measured in a fresh process, under an address-space
    limit of +1 GiB so that an unbounded allocation fails instead of swapping the machine)."""
    declared = 4 << 30 if case == "declares 4 GiB" else 1 << 20
    p = tmp_path / "bomb.mcap"
    _one_chunk_file(p, "zstd", declared, _zstd_rle_frame(4 << 30, content_size="no content" not in case))
    assert p.stat().st_size < 132_000
    res = _load_in_subprocess(p)
    assert res["error"] is not None and "\n" not in res["error"] and res["error"] != "MemoryError"
    if declared == 4 << 30:
        assert "refused the chunk at byte offset" in res["error"] and "declares 4294967296 bytes uncompressed" in res["error"]
        assert "--max-chunk-mb 4096" in res["error"]
    else:
        assert "decompresses to more than the 1048576 bytes it declares" in res["error"]
    assert res["rss_growth_kib"] < 64 * 1024, res


def test_inflating_lz4_chunk_is_bounded(tmp_path):
    """lz4 the same way: a ~2 MB frame of 512 MiB of zeros, declared as 512 MiB (over the ratio bound)
    or as 1 MiB (decompression stops at 1 MiB + 1 byte)."""
    import lz4.frame

    comp = lz4.frame.LZ4FrameCompressor()
    zeros = bytes(1 << 20)
    payload = comp.begin(source_size=512 << 20) + b"".join(comp.compress(zeros) for _ in range(512)) + comp.flush()
    assert len(payload) < 3 << 20
    p = tmp_path / "lz4bomb.mcap"
    for declared, match in ((512 << 20, r"refused the chunk .* declares 536870912 bytes"),
                            (1 << 20, r"decompresses to more than the 1048576 bytes it declares")):
        _one_chunk_file(p, "lz4", declared, payload)
        res = _load_in_subprocess(p)
        assert res["error"] is not None and re.search(match, res["error"]), res
        assert res["rss_growth_kib"] < 64 * 1024, res


def test_chunk_bound_and_override(tmp_path):
    """The bound lets real logs through (a stage at rest is the most compressible: ~11:1 with zstd)
    and refuses a chunk over ``max_chunk_bytes`` before decompressing it; the CLI says how to pass it."""
    from niasa_jax.cli import main

    assert chunk_bound(1000) == CHUNK_FLOOR_BYTES == 64 << 20
    assert chunk_bound(10 << 20) == 1000 << 20
    n = 20000
    t = np.arange(n) / 1000.0
    p = tmp_path / "still.mcap"
    write_log(p, t, np.zeros(n), np.zeros(n), np.zeros(n), chunk_size=4 << 20)
    lay = _layout(p.read_bytes())
    ratios = []
    data = p.read_bytes()
    for off, length in [(o, n_) for o, op, n_ in lay["records"] if op == 6]:
        usize = struct.unpack_from("<Q", data, off + 9 + 16)[0]
        ratios.append(usize / length)
    assert 5 < max(ratios) < CHUNK_MAX_RATIO / 5
    assert np.all(load_log(p).position == 0.0)
    with pytest.raises(NiasaError, match=r"refused the chunk at byte offset \d+ .* more than the bound of 100000 bytes \(max_chunk_bytes\)"):
        load_log(p, max_chunk_bytes=100_000)
    assert main(["inspect", str(p), "--max-chunk-mb", "0.1"]) == 2
    assert main(["inspect", str(p), "--max-chunk-mb", "8"]) == 0


def test_many_small_inflating_chunks_bounded_in_total(tmp_path):
    """300 valid chunks of 1.5 KB, each one 48 MiB message (under the 64 MiB floor, 14 GiB in all):
    refused once the chunks declare more than 100 x the file size in all, before decompressing."""
    big = 48 << 20
    head = struct.pack("<BQHIQQ", 5, big - 9, 1, 0, T0, T0)  # one Message record filling the chunk
    chunk = _chunk(big, "zstd", _zstd_rle_frame(big, prefix=head, fill=b"\0"))
    channel = _rec(4, struct.pack("<HH", 1, 0) + _mstr("/camera") + _mstr("cdr") + struct.pack("<I", 0))
    p = tmp_path / "many.mcap"
    p.write_bytes(_file(channel, *[chunk] * 300))
    size = p.stat().st_size
    with pytest.raises(NiasaError, match=rf"refused the chunk at byte offset \d+ .*the chunks up to it declare \d+ bytes uncompressed in a {size}-byte file"):
        scan_file(str(p), {})


def test_chunk_with_invalid_record_opcode_fails_fast(tmp_path):
    """A chunk of 8 MiB of zero bytes (opcode 0, length 0, repeated) is refused at its first record,
    instead of walking a million empty records."""
    import zstandard

    p = tmp_path / "zeros.mcap"
    _one_chunk_file(p, "zstd", 8 << 20, zstandard.ZstdCompressor().compress(bytes(8 << 20)))
    with pytest.raises(NiasaError, match=r"corrupted log: record at byte 0 of the chunk at byte offset \d+ .* has opcode 0x00"):
        load_log(p)


# ---------------------------------------------------------------------------------------------
# joint names and Foxglove's published protobuf schema (issue 14.6)


def _messages(path) -> dict[str, list]:
    """Raw (log_time, data) per topic through mcap's own reader."""
    from mcap.reader import make_reader

    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        for _s, ch, m in make_reader(fh).iter_messages(log_time_order=False):
            out.setdefault(ch.topic, []).append((m.log_time, m.data))
    return out


def test_protobuf_schema_is_foxglove_published(tmp_path):
    """The schema written is Foxglove's foxglove.JointStates (foxglove-schemas-protobuf 0.4.0, the
    compiled form of foxglove-sdk's schemas/proto/foxglove/JointState(s).proto), file for file; and
    the official compiled classes decode our messages."""
    from foxglove_schemas_protobuf import JointState_pb2, JointStates_pb2
    from google.protobuf import descriptor_pb2
    from mcap.reader import make_reader

    t, x, f, c = _signals(30)
    p = tmp_path / "pb.mcap"
    write_log(p, t, x, f, c, encoding="protobuf")
    with open(p, "rb") as fh:
        (schema,) = make_reader(fh).get_summary().schemas.values()
    assert (schema.name, schema.encoding) == ("foxglove.JointStates", "protobuf")
    ours = {fd.name: fd for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file}
    assert set(ours) == {"google/protobuf/timestamp.proto", "foxglove/JointState.proto", "foxglove/JointStates.proto"}
    for module in (JointState_pb2, JointStates_pb2):
        official = descriptor_pb2.FileDescriptorProto()
        module.DESCRIPTOR.CopyToProto(official)
        assert ours[official.name] == official, official.name

    # pinned: what Foxglove's .proto says (foxglove-sdk commit ca8a1ced, 2026-08-17)
    F = descriptor_pb2.FieldDescriptorProto
    (js,) = ours["foxglove/JointState.proto"].message_type
    assert [(fd.name, fd.number, fd.type, fd.proto3_optional) for fd in js.field] == [
        ("name", 1, F.TYPE_STRING, False), ("position", 2, F.TYPE_DOUBLE, True), ("velocity", 3, F.TYPE_DOUBLE, True),
        ("acceleration", 4, F.TYPE_DOUBLE, True), ("effort", 5, F.TYPE_DOUBLE, True)]
    (jss,) = ours["foxglove/JointStates.proto"].message_type
    assert [(fd.name, fd.number, fd.label, fd.type_name) for fd in jss.field] == [
        ("timestamp", 1, F.LABEL_OPTIONAL, ".google.protobuf.Timestamp"), ("joints", 2, F.LABEL_REPEATED, ".foxglove.JointState")]

    msgs = _messages(p)
    for i, (lt, data) in enumerate(msgs["/stage/joint_states"]):
        m = JointStates_pb2.JointStates.FromString(data)
        assert m.timestamp.ToNanoseconds() == lt and [j.name for j in m.joints] == ["x"]
        assert m.joints[0].position == x[i] and m.joints[0].effort == f[i] and not m.joints[0].HasField("velocity")
    m = JointStates_pb2.JointStates.FromString(msgs["/stage/joint_commands"][0][1])
    assert m.joints[0].position == c[0] and not m.joints[0].HasField("effort")


@pytest.mark.parametrize("encoding", ["ros2", "protobuf", "json"])
def test_official_decoders_read_every_encoding_and_the_joint_name(tmp_path, encoding):
    """mcap_ros2 (CDR), mcap_protobuf (protobuf) and plain json read what write_log writes, with the
    joint named from stage.joint; load_log finds it by name."""
    import json

    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory as PbFactory
    from mcap_ros2.decoder import DecoderFactory as Ros2Factory

    t, x, f, c = _signals(40)
    p = tmp_path / f"{encoding}.mcap"
    write_log(p, t, x, f, c, encoding=encoding, metadata={"stage": {"joint": "axis1"}})
    got: dict[str, list] = {}
    with open(p, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[Ros2Factory(), PbFactory()])
        for _s, ch, m in reader.iter_messages(log_time_order=True):
            if encoding == "json":
                d = json.loads(m.data)
                got.setdefault(ch.topic, []).append((d["name"], d["position"][0], d["effort"][0] if d["effort"] else None))
        if encoding != "json":
            for _s, ch, m, msg in reader.iter_decoded_messages(log_time_order=True):
                if encoding == "ros2":
                    row = (list(msg.name), msg.position[0], msg.effort[0] if len(msg.effort) else None)
                else:
                    j = msg.joints[0]
                    row = ([j.name for j in msg.joints], j.position, j.effort if j.HasField("effort") else None)
                got.setdefault(ch.topic, []).append(row)
    assert got["/stage/joint_states"] == [(["axis1"], x[i], f[i]) for i in range(40)]
    assert got["/stage/joint_commands"] == [(["axis1"], c[i], None) for i in range(40)]
    log = load_log(p, joint="axis1")
    assert np.array_equal(log.position, x) and np.array_equal(log.force, f) and np.array_equal(log.command, c)
    with pytest.raises(NiasaError, match=r"joint 'x' not found in the message at log time \d+ ns, which names 'axis1'; pass one of them with --joint"):
        load_log(p, joint="x")


def test_write_log_joint_name_default_and_conflict(tmp_path):
    t, x, f, c = _signals(10)
    p = tmp_path / "j.mcap"
    write_log(p, t, x, f, c)
    assert _cdr.decode_joint_state(_messages(p)["/stage/joint_states"][0][1]).name == ("x",)
    write_log(p, t, x, f, None, joint="stage_x")
    assert _cdr.decode_joint_state(_messages(p)["/stage/joint_states"][0][1]).name == ("stage_x",)
    with pytest.raises(NiasaError, match=r"joint 'a' contradicts the metadata's stage.joint 'b'"):
        write_log(p, t, x, f, c, joint="a", metadata={"stage": {"joint": "b"}})


def test_joint_by_name_in_multi_joint_cdr(tmp_path):
    """Two joints per JointState: by name, on the fast path (identical layout) and per message when
    the order of the names changes inside a chunk; absent names and conflicting options are errors."""
    n = 400
    rng = np.random.default_rng(3)
    px, py, fx, fy = (rng.normal(size=n) for _ in range(4))
    t_ns = [T0 + i * 1_000_000 for i in range(n)]

    def msg(i, order):
        vals = {"x": (px[i], fx[i]), "y": (py[i], fy[i])}
        return _cdr.encode_joint_state(0, 0, [vals[k][0] for k in order], (), [vals[k][1] for k in order], name=list(order))

    p = tmp_path / "two.mcap"
    _raw_log(p, [(tn, msg(i, "yx")) for i, tn in enumerate(t_ns)], chunk_size=4096)
    log = load_log(p, joint="x", command_topic=None)
    assert np.array_equal(log.position, px) and np.array_equal(log.force, fx)
    assert np.array_equal(load_log(p, command_topic=None).position, py)  # by index: element 0 is y
    assert np.array_equal(load_log(p, joint="x", position_field="position", force_field="effort", command_topic=None).force, fx)
    scan = scan_file(str(p), {"/stage/joint_states": Want("/stage/joint_states", {"position": (Joint("x"), "position")})})
    assert scan.fast_messages == n

    q = tmp_path / "swapped.mcap"
    _raw_log(q, [(tn, msg(i, "yx" if i % 3 else "xy")) for i, tn in enumerate(t_ns)], chunk_size=4096)
    log = load_log(q, joint="x", command_topic=None)
    assert np.array_equal(log.position, px) and np.array_equal(log.force, fx)

    with pytest.raises(NiasaError, match=r"joint 'z' not found in the message at log time \d+ ns, which names 'y', 'x'"):
        load_log(p, joint="z", command_topic=None)
    with pytest.raises(NiasaError, match=r"field path 'effort\[1\]' selects element 1 while --joint 'x' selects the element by name"):
        load_log(p, joint="x", force_field="effort[1]", command_topic=None)
    old = tmp_path / "unnamed.mcap"
    _raw_log(old, [_state(tn, 0.0, 0.0) for tn in t_ns[:5]])
    with pytest.raises(NiasaError, match=r"joint 'x' not found .* which names no joints"):
        load_log(old, joint="x")


def test_joint_by_name_in_foxglove_protobuf_and_json(tmp_path):
    """foxglove.JointStates written with Foxglove's own compiled classes (mcap_protobuf's writer),
    two joints whose order changes between messages; and the same in JSON."""
    import json

    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    from mcap.writer import Writer
    from mcap_protobuf.writer import Writer as PbWriter

    n = 60
    px, fx = np.arange(n) * 1e-6, np.arange(n) * 0.5
    p = tmp_path / "fox.mcap"
    with open(p, "wb") as fh:
        w = PbWriter(fh)
        for i in range(n):
            m = JointStates()
            m.timestamp.FromNanoseconds(T0 + i * 10**6)
            joints = [dict(name="x", position=px[i], effort=fx[i]), dict(name="gripper", position=-1.0, effort=9.0)]
            for j in (joints if i % 2 else joints[::-1]):
                m.joints.add(**j)
            w.write_message("/stage/joint_states", m, log_time=T0 + i * 10**6, publish_time=T0 + i * 10**6)
        w.finish()
    log = load_log(p, joint="x")
    assert np.array_equal(log.position, px) and np.array_equal(log.force, fx) and log.command is None
    with pytest.raises(NiasaError, match=r"joint 'y' not found .* which names 'gripper', 'x'"):
        load_log(p, joint="y")

    q = tmp_path / "two.json.mcap"
    with open(q, "wb") as fh:
        w = Writer(fh)
        w.start()
        ch = w.register_channel("/stage/joint_states", "json", 0)
        for i in range(n):
            order = ["x", "gripper"] if i % 2 else ["gripper", "x"]
            vals = {"x": (px[i], fx[i]), "gripper": (-1.0, 9.0)}
            d = {"name": order, "position": [vals[k][0] for k in order], "effort": [vals[k][1] for k in order]}
            w.add_message(ch, T0 + i * 10**6, json.dumps(d).encode(), T0 + i * 10**6)
        w.finish()
    log = load_log(q, joint="x")
    assert np.array_equal(log.position, px) and np.array_equal(log.force, fx)


def test_cli_joint_option(tmp_path, capsys):
    from niasa_jax.cli import main

    t, x, f, c = _signals(50)
    p = tmp_path / "j.mcap"
    write_log(p, t, x, f, c, joint="stage")
    assert main(["inspect", str(p), "--joint", "stage", "--json"]) == 0
    capsys.readouterr()
    assert main(["inspect", str(p), "--joint", "x"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "joint 'x' not found" in err and "which names 'stage'" in err
